"""Checkpoint averaging: hand-computed means, integer buffers kept, mismatches refused,
and a round trip through the CLI that loads as a shipped checkpoint does."""

from __future__ import annotations

import pytest
import torch

from vipose.service.vision.network import VIPoseNet, lite_config, load_checkpoint, save_checkpoint
from vipose.training.average import average_state_dicts, main


def test_weighted_mean_by_hand() -> None:
    a = {"w": torch.tensor([1.0, 2.0]), "n": torch.tensor(3)}
    b = {"w": torch.tensor([3.0, 6.0]), "n": torch.tensor(9)}
    out = average_state_dicts([a, b], [1.0, 3.0])  # weights normalised: 0.25, 0.75
    torch.testing.assert_close(out["w"], torch.tensor([2.5, 5.0]))
    assert out["n"].item() == 3  # an integer buffer (a counter) is the first's
    torch.testing.assert_close(average_state_dicts([a], [2.0])["w"], a["w"])


def test_mismatches_are_refused() -> None:
    a = {"w": torch.zeros(2)}
    with pytest.raises(ValueError, match="shapes"):
        average_state_dicts([a, {"w": torch.zeros(3)}], [1, 1])
    with pytest.raises(ValueError, match="different parameters"):
        average_state_dicts([a, {"v": torch.zeros(2)}], [1, 1])
    with pytest.raises(ValueError, match="one weight"):
        average_state_dicts([a, a], [1])
    with pytest.raises(ValueError, match=">= 0"):
        average_state_dicts([a, a], [1, -1])


def test_cli_writes_the_mean_of_two_checkpoints(tmp_path) -> None:
    paths = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        model = VIPoseNet(lite_config())
        paths.append(tmp_path / f"m{seed}.pt")
        save_checkpoint(paths[-1], model, {"object_mesh_hash": "generic:test",
                                           "training_command": f"vipose-train --seed {seed}",
                                           "stage": "visual"})
    out = tmp_path / "soup.pt"
    assert main([str(p) for p in paths] + ["--out", str(out)]) == 0
    soup, meta = load_checkpoint(out)
    (m0, _), (m1, _) = load_checkpoint(paths[0]), load_checkpoint(paths[1])
    name = next(k for k, v in soup.state_dict().items() if v.is_floating_point())
    torch.testing.assert_close(soup.state_dict()[name],
                               (m0.state_dict()[name] + m1.state_dict()[name]) / 2)
    assert meta["stage"] == "average" and meta["object_mesh_hash"] == "generic:test"
    assert meta["training_command"].startswith("vipose-train ")
    assert main([str(paths[0]), "--weights", "1", "2", "--out", str(out)]) == 2
