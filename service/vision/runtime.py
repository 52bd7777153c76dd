"""Which inference runtime runs the network: torch (a frozen TorchScript trace) or
ONNX Runtime's CPU execution provider (an ONNX export of the same model, made at
load time). Torch-free at import: the service's config validates against
:data:`RUNTIMES` without loading torch. docs/performance.md, "Runtime", has the
measurements behind the default."""

from __future__ import annotations

import importlib.util
import io
import logging
import warnings
from typing import Any

import numpy as np

__all__ = ["DEFAULT_RUNTIME", "RUNTIMES", "OnnxHead", "onnxruntime_version", "resolve_runtime"]

log = logging.getLogger(__name__)

#: ``torch``: the traced PyTorch forward; ``onnxruntime``: ONNX Runtime, CPU EP,
#: float32 (the optional ``[onnx]`` extra).
RUNTIMES = ("torch", "onnxruntime")

#: The service's ``models.runtime`` and the evaluator's default: ONNX Runtime, the
#: faster on the measured CPU at every batch size, with the same evaluator figures
#: (docs/performance.md, "Runtime"); torch where it is not installed.
DEFAULT_RUNTIME = "onnxruntime"

_warned: set[str] = set()


def _warn_once(msg: str) -> None:
    if msg not in _warned:
        _warned.add(msg)
        log.warning(msg)


def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # e.g. a module set to None in sys.modules
        return False


def onnxruntime_version() -> str | None:
    """The installed onnxruntime's version, or None when it is not installed."""
    if not _importable("onnxruntime"):
        return None
    import onnxruntime

    return str(onnxruntime.__version__)


def resolve_runtime(runtime: str, precision: str = "float32", device: Any = "cpu") -> str:
    """The runtime a predictor uses: ``runtime`` where it can run, else ``"torch"``
    with one log line saying why (onnxruntime or onnx not installed, a device other than
    the CPU, or bfloat16, which only the torch path has). ValueError for an
    unknown name."""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
    if runtime == "torch":
        return runtime
    why = None
    if str(device).split(":")[0] != "cpu":
        why = f"it is used on the CPU only (device {device})"
    elif precision != "float32":
        why = f"it runs float32 only (precision {precision})"
    elif onnxruntime_version() is None or not _importable("onnx"):
        # onnx: torch's exporter needs it
        why = "onnxruntime or onnx is not installed (pip install 'vipose[onnx]')"
    if why:
        _warn_once(f"models.runtime = onnxruntime: {why}; using torch")
        return "torch"
    return runtime


class OnnxHead:
    """One head of a :class:`~.network.VIPoseNet` as an ONNX Runtime session.

    ``(B, H, W, 3)`` uint8 crops (and, with ``with_imu``, a ``(B or 1, 6, K)``
    float32 window) in, ``(B, 6)`` float32 out, as the predictor's numpy call:
    the NHWC-to-NCHW permute and the float conversion are part of the graph.
    Exported in memory (batch dynamic) from ``model`` as it is, so fold its
    BatchNorm first. ``threads``: ONNX Runtime's intra-op threads (the service
    passes torch's).
    """

    def __init__(self, model: Any, with_imu: bool, threads: int = 1) -> None:
        import onnxruntime as ort
        import torch

        cfg = model.cfg
        self.with_imu = with_imu
        gen = torch.Generator().manual_seed(0)
        img = torch.randint(0, 256, (2, cfg.in_h, cfg.in_w, 3), generator=gen,
                            dtype=torch.uint8)
        args: tuple = (img, img.flip(0))
        names = ["img_t", "img_r"]
        axes = {"img_t": {0: "batch"}, "img_r": {0: "batch"}, "pose": {0: "batch"}}
        if with_imu:
            args += (torch.randn(2, 6, cfg.imu_len, generator=gen),)
            names.append("imu")
            axes["imu"] = {0: "imu_batch"}  # B windows or one shared
        buf = io.BytesIO()
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript-based exporter's notices
            torch.onnx.export(_NhwcUint8(model).eval(), args, buf, input_names=names,
                              output_names=["pose"], dynamic_axes=axes, opset_version=17,
                              dynamo=False)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(0, int(threads))
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3  # errors only
        self.session = ort.InferenceSession(buf.getvalue(), opts,
                                            providers=["CPUExecutionProvider"])
        self.onnx_bytes = len(buf.getvalue())

    def __call__(self, img_t: np.ndarray, img_r: np.ndarray,
                 imu: np.ndarray | None = None) -> np.ndarray:
        feeds = {"img_t": np.ascontiguousarray(img_t, np.uint8),
                 "img_r": np.ascontiguousarray(img_r, np.uint8)}
        if self.with_imu:
            feeds["imu"] = np.ascontiguousarray(imu, np.float32)
        return self.session.run(None, feeds)[0]


def _NhwcUint8(model: Any) -> Any:
    """``model`` behind the predictor's input conversion (uint8 NHWC -> float NCHW)."""
    import torch

    class NhwcUint8(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, img_t: torch.Tensor, img_r: torch.Tensor,
                    imu: torch.Tensor | None = None) -> torch.Tensor:
            a = img_t.permute(0, 3, 1, 2).float()
            b = img_r.permute(0, 3, 1, 2).float()
            return self.model(a, b, imu)

    return NhwcUint8()
