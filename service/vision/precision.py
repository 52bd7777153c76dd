"""Which float precision the network runs in (torch-free at import: the service's
config module validates against :data:`PRECISIONS` without loading torch)."""

from __future__ import annotations

from typing import Any

__all__ = ["PRECISIONS", "fast_bfloat16", "resolve_precision"]

#: ``float32``; ``bfloat16`` (autocast over the visual branch: its convolutions and
#: correlation product in bf16); ``int8`` (the visual head as a statically
#: quantised ONNX Runtime graph, CPU only: int8 convolutions, the rest float32;
#: made beside the checkpoint by ``python -m vipose.training.quantize``);
#: ``auto``: bfloat16 where it is native, else float32 (never int8: it moves
#: the evaluator's figures, docs/performance.md).
PRECISIONS = ("float32", "bfloat16", "int8", "auto")


def fast_bfloat16(device: Any) -> bool:
    """Whether bfloat16 matrix products are native on ``device`` (a torch.device or
    its name): CUDA with bf16, or a CPU with AMX tiles (oneDNN then runs bf16
    convolutions on them; without AMX, CPU bf16 is emulated and slower than
    float32)."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    try:  # a private probe; any failure means "don't know" -> no
        return bool(torch.backends.mkldnn.is_available() and torch.cpu._is_amx_tile_supported())
    except Exception:
        return False


def resolve_precision(precision: str, device: Any = "cpu") -> str:
    """``"float32"``, ``"bfloat16"`` or ``"int8"``: ``"auto"`` picks bfloat16 where
    it is native (:func:`fast_bfloat16`), else float32. ValueError for an unknown
    name."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        return "bfloat16" if fast_bfloat16(device) else "float32"
    return precision
