"""Weight averaging of checkpoints of one architecture (a "model soup").

Averaging a fine-tuned model with the model it started from often keeps what
each does best (Wortsman et al., "Robust fine-tuning of zero-shot models",
CVPR 2022: WiSE-FT): beyond the paper, used here to combine two DAgger rounds.
Which mix ships is decided on validation recordings, like every setting.

    python -m vipose.training.average A.pt B.pt --weights 0.5 0.5 --out C.pt --fp16
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence

import torch

from vipose.service.vision.network import load_checkpoint, save_checkpoint

__all__ = ["average_state_dicts", "main"]


def average_state_dicts(states: Sequence[Mapping[str, torch.Tensor]],
                        weights: Sequence[float]) -> dict[str, torch.Tensor]:
    """``sum_i w_i * states[i][k]`` per key, the weights normalised to sum 1;
    float tensors in float32, integer ones (counters) taken from the first.
    Raises ValueError when the keys or shapes differ or a weight is negative."""
    if not states or len(states) != len(weights):
        raise ValueError(f"expected one weight per state dict, got {len(states)} states "
                         f"and {len(weights)} weights")
    if min(weights) < 0 or sum(weights) <= 0:
        raise ValueError(f"weights must be >= 0 and not all 0, got {list(weights)}")
    total = float(sum(weights))
    keys = list(states[0])
    out: dict[str, torch.Tensor] = {}
    for s in states[1:]:
        if list(s) != keys:
            raise ValueError("the checkpoints hold different parameters (another architecture)")
    for k in keys:
        first = states[0][k]
        if any(s[k].shape != first.shape for s in states[1:]):
            raise ValueError(f"{k}: shapes differ between the checkpoints")
        if not first.is_floating_point():
            out[k] = first.clone()
            continue
        acc = torch.zeros(first.shape, dtype=torch.float32)
        for s, w in zip(states, weights, strict=True):
            acc += s[k].to(torch.float32) * (float(w) / total)
        out[k] = acc
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m vipose.training.average",
        description="Average checkpoints of one architecture into one (a model soup).",
        epilog="example: python -m vipose.training.average out/a.pt out/b.pt --weights 0.5 "
               "0.5 --out out/soup.pt --fp16")
    p.add_argument("checkpoints", nargs="+", help="vipose-train checkpoints (.pt)")
    p.add_argument("--weights", nargs="+", type=float, default=None,
                   help="one weight per checkpoint (default: equal)")
    p.add_argument("--out", required=True, help="the averaged checkpoint")
    p.add_argument("--fp16", action="store_true", help="store the result in float16")
    args = p.parse_args(argv)
    weights = args.weights or [1.0] * len(args.checkpoints)
    try:
        loaded = [load_checkpoint(c) for c in args.checkpoints]
        state = average_state_dicts([m.state_dict() for m, _ in loaded], weights)
    except (ValueError, OSError) as e:
        print(f"average: error: {e}", file=sys.stderr)
        return 2
    model, meta = loaded[0]
    model.load_state_dict(state)
    meta = dict(meta)
    meta["stage"] = "average"
    meta["training_command"] = "vipose-train runs averaged: " + json.dumps(
        {"command": " ".join(["python -m vipose.training.average", *sys.argv[1:]]),
         "parts": [{"checkpoint": c, "weight": w, "training_command":
                    m.get("training_command")} for c, w, (_, m) in
                   zip(args.checkpoints, weights, loaded, strict=True)]})
    save_checkpoint(args.out, model, meta, dtype=torch.float16 if args.fp16 else torch.float32)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
