"""Which inference runtime runs the network: torch (a frozen TorchScript trace) or
ONNX Runtime's CPU execution provider (an ONNX export of the same model, made at
load time, or read from an on-disk cache of earlier exports). Torch-free at
import: the service's config validates against :data:`RUNTIMES` without loading
torch. docs/performance.md, "Runtime", has the measurements behind the default."""

from __future__ import annotations

import hashlib
import importlib.util
import io
import logging
import os
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DEFAULT_RUNTIME", "INT8_WEIGHTS_KEY", "Int8GraphError", "ONNX_CACHE_ENTRIES",
           "RUNTIMES", "OnnxHead", "cpu_has_vnni", "export_onnx", "file_sha256",
           "int8_graph_path", "onnx_cache_key", "onnxruntime_version", "read_int8_graph",
           "resolve_runtime", "warn_once"]

log = logging.getLogger(__name__)

#: ``torch``: the traced PyTorch forward; ``onnxruntime``: ONNX Runtime, CPU EP,
#: float32 (the optional ``[onnx]`` extra).
RUNTIMES = ("torch", "onnxruntime")

#: The service's ``models.runtime`` and the evaluator's default: ONNX Runtime, the
#: faster on the measured CPU at every batch size, with the same evaluator figures
#: (docs/performance.md, "Runtime"); torch where it is not installed.
DEFAULT_RUNTIME = "onnxruntime"

#: Exported heads an ONNX cache directory keeps (least recently used removed).
ONNX_CACHE_ENTRIES = 8

_OPSET = 17

#: Metadata key of an int8 graph: the sha256 of the checkpoint file it was made from.
INT8_WEIGHTS_KEY = "vipose.weights_sha256"

_warned: set[str] = set()


def warn_once(msg: str) -> None:
    """Log ``msg`` as a warning the first time this process says it."""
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
    unknown name. (int8 runs on onnxruntime only: the predictor falls back to
    float32 where this returns torch.)"""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
    if runtime == "torch":
        return runtime
    why = None
    if str(device).split(":")[0] != "cpu":
        why = f"it is used on the CPU only (device {device})"
    elif precision not in ("float32", "int8"):
        why = f"it runs float32 and int8 only (precision {precision})"
    elif onnxruntime_version() is None or not _importable("onnx"):
        # onnx: torch's exporter needs it
        why = "onnxruntime or onnx is not installed (pip install 'vipose[onnx]')"
    if why:
        warn_once(f"models.runtime = onnxruntime: {why}; using torch")
        return "torch"
    return runtime


def _code_version() -> str:
    """sha256 of the code an export depends on (this module, the network's)."""
    from . import network

    h = hashlib.sha256()
    for path in (__file__, network.__file__):
        h.update(Path(path).read_bytes())
    return h.hexdigest()


def onnx_cache_key(model: Any, with_imu: bool) -> str:
    """The cache key of one head's export: sha256 over the weights as loaded (names,
    dtypes, shapes, bytes), the network config, the head, the opset, torch's version
    and :func:`_code_version`. Any change to one of them is another key."""
    import torch

    h = hashlib.sha256()
    h.update(f"{_code_version()}|{torch.__version__}|{_OPSET}|{with_imu}|"
             f"{model.cfg!r}".encode())
    for name, t in model.state_dict().items():
        t = t.detach().cpu().contiguous().reshape(-1)
        h.update(f"|{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class OnnxHead:
    """One head of a :class:`~.network.VIPoseNet` as an ONNX Runtime session.

    ``(B, H, W, 3)`` uint8 crops (and, with ``with_imu``, a ``(B or 1, 6, K)``
    float32 window) in, ``(B, 6)`` float32 out (``(B, 7)`` with the visibility
    head), as the predictor's numpy call: the NHWC-to-NCHW permute and the float
    conversion are part of the graph.
    Exported in memory (batch dynamic) from ``model`` as it is, so fold its
    BatchNorm first. ``threads``: ONNX Runtime's intra-op threads (the service
    passes torch's).

    ``cache_dir``: exports are kept there as ``<onnx_cache_key>.onnx`` and read
    back instead of exporting again (the export and the ``onnx`` import take
    seconds); an entry that does not load is exported again. ``cached`` says
    whether this head came from the cache.

    ``graph``: ONNX bytes to run instead of an export of ``model`` (the int8
    graph of :func:`read_int8_graph`; neither exported nor cached).
    """

    def __init__(self, model: Any, with_imu: bool, threads: int = 1,
                 cache_dir: str | os.PathLike | None = None,
                 graph: bytes | None = None) -> None:
        import onnxruntime as ort

        self.with_imu = with_imu
        self.cached = False
        self.cache_path: Path | None = None
        data = graph
        if graph is None and cache_dir is not None:
            self.cache_path = Path(cache_dir) / f"{onnx_cache_key(model, with_imu)}.onnx"
            data = _read_cached(self.cache_path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(0, int(threads))
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3  # errors only
        session = None
        if data is not None:
            try:
                session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
                self.cached = True
            except Exception as e:  # a damaged entry: export again
                log.warning("ONNX cache entry %s does not load (%s); exporting again",
                            self.cache_path, e)
        if session is None and graph is not None:
            session = ort.InferenceSession(graph, opts, providers=["CPUExecutionProvider"])
        if session is None:
            data = export_onnx(model, with_imu)
            session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
            if self.cache_path is not None:
                _write_cached(self.cache_path, data)
        self.session = session
        self.onnx_bytes = len(data)

    def forget(self) -> None:
        """Remove this head's cache entry (the predictor's check refused it)."""
        if self.cache_path is not None:
            self.cache_path.unlink(missing_ok=True)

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


def int8_graph_path(checkpoint: str | os.PathLike) -> Path:
    """Where the int8 graph of a checkpoint lives: beside it, ``<stem>.int8.onnx``
    (``lite.pt`` -> ``lite.int8.onnx``)."""
    p = Path(checkpoint)
    return p.with_name(f"{p.stem}.int8.onnx")


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cpu_has_vnni() -> bool:
    """Whether this CPU has VNNI (``avx512_vnni``, ``avx_vnni`` or AMX int8) by
    ``/proc/cpuinfo``; False where that cannot be read. Without it ONNX Runtime's
    int8 products are no faster than float32 and may saturate (16-bit
    intermediate sums), so the int8 graph is neither fast nor the measured one."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return False
    flags = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[-1].split())
            break
    return bool(flags & {"avx512_vnni", "avx_vnni", "amx_int8"})


class Int8GraphError(RuntimeError):
    """A checkpoint's int8 graph is missing, unreadable or made from other weights."""


def read_int8_graph(checkpoint: str | os.PathLike) -> bytes:
    """The bytes of ``checkpoint``'s int8 graph (:func:`int8_graph_path`), checked
    to be made from this checkpoint file (its :data:`INT8_WEIGHTS_KEY` metadata).

    Raises:
        Int8GraphError: missing, unreadable, or made from other weights (the
            message says how to make it), or onnx not installed.
    """
    try:
        import onnx
    except ImportError:
        raise Int8GraphError("onnx is not installed (pip install 'vipose[onnx]')") from None
    path = int8_graph_path(checkpoint)
    make = f"make it with: python -m vipose.training.quantize {checkpoint}"
    try:
        data = path.read_bytes()
        graph = onnx.load_from_string(data)
    except FileNotFoundError:
        raise Int8GraphError(f"no int8 graph {path} for {checkpoint}; {make}") from None
    except Exception as e:  # OSError, a damaged protobuf
        raise Int8GraphError(f"int8 graph {path} cannot be read ({e}); {make}") from None
    meta = {p.key: p.value for p in graph.metadata_props}
    if meta.get(INT8_WEIGHTS_KEY) != file_sha256(checkpoint):
        raise Int8GraphError(f"int8 graph {path} was made from other weights than "
                             f"{checkpoint}; {make}")
    return data


def export_onnx(model: Any, with_imu: bool) -> bytes:
    """One head of ``model`` as ONNX bytes: uint8 NHWC crops (and the IMU window)
    in, batch dynamic; what :class:`OnnxHead` runs (fold the BatchNorm first)."""
    import torch

    cfg = model.cfg
    gen = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (2, cfg.in_h, cfg.in_w, 3), generator=gen, dtype=torch.uint8)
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
                          output_names=["pose"], dynamic_axes=axes, opset_version=_OPSET,
                          dynamo=False)
    return buf.getvalue()


def _read_cached(path: Path) -> bytes | None:
    """The entry's bytes (its time touched: the pruning is least recently used), or None."""
    try:
        data = path.read_bytes()
        os.utime(path)
    except OSError:
        return None
    return data


def _write_cached(path: Path, data: bytes) -> None:
    """Write an entry atomically, then prune the directory to :data:`ONNX_CACHE_ENTRIES`;
    a cache that cannot be written is logged, never fatal."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".onnx")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        entries = sorted(path.parent.glob("*.onnx"), key=lambda p: p.stat().st_mtime)
        for old in entries[:-ONNX_CACHE_ENTRIES]:
            old.unlink(missing_ok=True)
    except OSError as e:
        log.warning("ONNX cache %s not written (%s)", path.parent, e)
