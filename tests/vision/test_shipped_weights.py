"""The shipped checkpoints: load (weights only), say how they were made, stay
compact, and run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vipose.service.vision.network import load_checkpoint
from vipose.service.vision.refiner import NetworkPredictor

WEIGHTS = Path(__file__).resolve().parents[2] / "service" / "weights"


@pytest.mark.parametrize("name, trained_on", [
    ("lite.pt", "generic:cracker_box,sugar_box,tomato_soup_can,mustard_bottle,large_clamp,"
                "procedural:0-399"),
    ("generic_procedural.pt", "generic:procedural:0-63"),
])
def test_shipped_checkpoint(name: str, trained_on: str) -> None:
    path = WEIGHTS / name
    assert path.stat().st_size < 10e6  # the "under ~10 MB each"
    model, meta = load_checkpoint(path)
    assert meta["preset"] == "lite" and meta["storage_dtype"] == "float16"
    assert meta["object_mesh_hash"] == trained_on
    assert meta["training_command"].startswith("vipose-train ")
    cfg = model.cfg
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (2, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
    imu = rng.standard_normal((2, 6, cfg.imu_len)).astype(np.float32)
    predict = NetworkPredictor(model, trace=False)
    out = predict(img, img, imu)
    assert out.shape == (2, 6) and np.all(np.isfinite(out))
    if name == "lite.pt":  # the default tracker's visibility gate reads this head
        assert cfg.visibility_head and meta["stage"] == "visibility"
        assert predict.last_visibility.shape == (2,)
        assert np.all((predict.last_visibility >= 0) & (predict.last_visibility <= 1))
