"""The network as the tracker's ``predict`` callable (numpy in, numpy out)."""

from __future__ import annotations

import logging
import os
import threading
import warnings

import numpy as np
import torch

from .network import VIPoseNet, split_visibility
from .precision import resolve_precision
from .runtime import DEFAULT_RUNTIME, OnnxHead, cpu_has_vnni, resolve_runtime, warn_once

__all__ = ["NetworkPredictor"]

log = logging.getLogger(__name__)

# A traced forward may differ from the eager one by float rounding only (fused
# ops, folded constants); anything larger means the trace is wrong.
_TRACE_TOL = 1e-3
# bfloat16 keeps 8 bits of mantissa: on the trace's random inputs the output
# (metres, radians) differs from float32's by ~1e-3; this bound only catches a
# broken trace. The accuracy that matters is the evaluator's (README).
_BF16_TOL = 5e-2


class _Autocast(torch.nn.Module):
    """The model with its visual branch under autocast to bfloat16 (its
    convolutions and the correlation's matrix product in bf16: nearly all of the
    compute); the inertial branch and the heads stay float32, which keeps the
    output closer to float32's (docs/performance.md, "Precision")."""

    def __init__(self, model: VIPoseNet, device_type: str) -> None:
        super().__init__()
        self.model = model
        self.device_type = device_type

    def forward(self, img_t: torch.Tensor, img_r: torch.Tensor,
                imu: torch.Tensor | None = None) -> torch.Tensor:
        with torch.autocast(self.device_type, dtype=torch.bfloat16):
            feat = self.model.visual(img_t, img_r)
        feat = feat.float()
        return self.model.with_visibility(self.model.from_features(feat, imu), feat)


class NetworkPredictor:
    """``predict(img_t, img_r, imu) -> (B, 6)`` with a :class:`VIPoseNet`.

    ``use_imu=False`` always uses the visual head (the visual-only baseline),
    whatever IMU window it is given. Batches go through the network at once.

    ``trace=True`` (the default) runs a frozen TorchScript trace of the model
    (made on the first call of each head, checked once against the eager
    forward, eager kept if they disagree): one C++ call per forward instead of
    ~100 Python-dispatched ops, so other Python threads (Zenoh callbacks,
    queries) cannot stall it: eager torch takes the GIL back after every op and
    may wait a whole switch interval each time (docs/service.md, "Why the
    network is traced and the heap frozen"; timings in docs/performance.md).

    ``precision="bfloat16"`` runs the visual branch (convolutions, correlation)
    in bfloat16 under autocast (``"auto"``: where that is native, see
    :func:`.precision.fast_bfloat16`); the weights stay float32.
    ``precision="int8"`` runs the visual head as ``int8_graph`` (the bytes of
    :func:`.runtime.read_int8_graph`: int8 convolutions calibrated on training
    pairs) on ONNX Runtime, whatever ``runtime`` says; the fused head stays
    float32. Without the graph, off the CPU or without onnxruntime it runs
    float32, with one log line.

    ``runtime="onnxruntime"`` runs each head as an ONNX Runtime session
    (:class:`.runtime.OnnxHead`, exported on :meth:`prepare` or the first call
    and checked once against the eager forward like the trace); torch where it
    cannot (:func:`.runtime.resolve_runtime`). None: :data:`.runtime.DEFAULT_RUNTIME`.
    ``onnx_cache``: a directory keeping the exports for the next load (a cached
    head is checked the same way, and exported again if it fails).

    A model with the visibility head (``cfg.visibility_head``) runs it in the
    same graph: :attr:`last_visibility` then holds the (B,) visible shares the
    calling thread's last call predicted (None without the head). It is kept per
    thread, so rig threads sharing one predictor each read their own.
    """

    def __init__(self, model: VIPoseNet, use_imu: bool = True,
                 device: str | torch.device = "cpu", trace: bool = True,
                 precision: str = "float32", runtime: str | None = None,
                 onnx_cache: str | os.PathLike | None = None,
                 int8_graph: bytes | None = None) -> None:
        # channels-last weights: the camera crops arrive as NHWC arrays (permuted
        # to NCHW views with channels-last strides), and oneDNN's convolutions run
        # channels-last without reordering every layer's input (docs/performance.md).
        self.model = model.to(device).eval().to(memory_format=torch.channels_last)
        self.use_imu = use_imu
        self.device = torch.device(device)
        self.trace = trace
        self.precision = resolve_precision(precision, self.device)
        self._int8 = self._int8_graph(int8_graph) if self.precision == "int8" else None
        if self.precision == "int8" and self._int8 is None:
            self.precision = "float32"
        self._run = (_Autocast(self.model, self.device.type).eval()
                     if self.precision == "bfloat16" else self.model)
        self._traced: dict[bool, torch.jit.ScriptModule | None] = {}
        self.runtime = "onnxruntime" if self._int8 is not None else \
            resolve_runtime(runtime or DEFAULT_RUNTIME, self.precision, self.device)
        self._onnx: dict[bool, OnnxHead] = {}
        self.onnx_cache = onnx_cache
        self._local = threading.local()

    def _int8_graph(self, graph: bytes | None) -> bytes | None:
        """``graph`` where int8 can run here, else None with one log line."""
        why = None
        if self.device.type != "cpu":
            why = f"it runs on the CPU only (device {self.device})"
        elif graph is None:
            why = ("no int8 graph beside the checkpoint "
                   "(python -m vipose.training.quantize CHECKPOINT makes it)")
        elif resolve_runtime("onnxruntime", "int8", self.device) != "onnxruntime":
            why = "it runs on onnxruntime, which is not installed (pip install 'vipose[onnx]')"
        if why:
            log.warning("models.precision = int8: %s; using float32", why)
            return None
        if not cpu_has_vnni():
            warn_once("models.precision = int8 on a CPU without VNNI: ONNX Runtime's int8 "
                      "products are no faster than float32 there and may saturate, so its "
                      "figures are not the measured ones (docs/performance.md, \"int8\"); "
                      "running it as asked")
        return graph

    @property
    def traced(self) -> bool:
        """Whether the head in use runs as one graph, traced or as an ONNX Runtime
        session (False before :meth:`prepare` or the first call, or when that failed)."""
        if self.runtime == "onnxruntime":
            return self.use_imu in self._onnx
        return self._traced.get(self.use_imu) is not None

    @property
    def onnx_cached(self) -> bool:
        """Whether the ONNX Runtime session in use came from ``onnx_cache``."""
        head = self._onnx.get(self.use_imu) if self.runtime == "onnxruntime" else None
        return head is not None and head.cached

    @property
    def last_visibility(self) -> np.ndarray | None:
        """(B,) visible shares (0-1) of this thread's last call; None without the
        visibility head or before a call."""
        return getattr(self._local, "visibility", None)

    @property
    def module(self) -> torch.nn.Module:
        """The eager module a forward runs (the model, or it under the bf16 autocast
        of the visual branch): what the trace is made of."""
        return self._run

    @property
    def input_hw(self) -> tuple[int, int]:
        """(height, width) the network takes."""
        return self.model.cfg.in_h, self.model.cfg.in_w

    def prepare(self) -> None:
        """Build the trace (or the ONNX Runtime session) of the head this predictor
        uses now (it is otherwise built on the first call, which then takes ~1 s)."""
        if self.runtime == "onnxruntime" and self._onnx_head(self.use_imu) is not None:
            return
        if self.trace and self.use_imu not in self._traced:
            self._traced[self.use_imu] = self._make_trace(self.use_imu)

    def _make_trace(self, with_imu: bool) -> torch.jit.ScriptModule | None:
        """Frozen trace of one head at batch 2 (the batch size stays dynamic)."""
        cfg = self.model.cfg
        gen = torch.Generator().manual_seed(0)
        a = torch.rand(2, 3, cfg.in_h, cfg.in_w, generator=gen) * 255
        b = torch.rand(2, 3, cfg.in_h, cfg.in_w, generator=gen) * 255
        inputs = (a, b, torch.randn(2, 6, cfg.imu_len, generator=gen)) if with_imu else (a, b)
        inputs = tuple(x.to(self.device) for x in inputs)
        try:
            with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # TracerWarnings about constant sizes
                traced = torch.jit.freeze(torch.jit.trace(self._run, inputs, check_trace=False))
                tol = _BF16_TOL if self.precision == "bfloat16" else _TRACE_TOL
                checks = [tuple(t[:1].expand(n, *t.shape[1:]).contiguous() for t in inputs)
                          for n in (1, 2, 3)]  # batch sizes other than the traced one too
                if with_imu:  # and one IMU window shared by a batch
                    checks.append((inputs[0], inputs[1], inputs[2][:1]))
                for x in checks:
                    # against the float32 eager forward: a trace in bf16 must stay close
                    err = (traced(*x) - self.model(*x)).abs().max().item()
                    if not err <= tol:
                        raise RuntimeError(f"traced output differs by {err:.3g} for inputs "
                                           f"{[tuple(t.shape) for t in x]}")
        except Exception as e:  # tracing is an optimisation: never fatal
            log.warning("network trace failed (%s); using the eager forward", e)
            return None
        return traced

    def _onnx_head(self, with_imu: bool) -> OnnxHead | None:
        """The ONNX Runtime session of one head, made and checked on first use; on
        any failure the predictor goes back to torch (logged once)."""
        head = self._onnx.get(with_imu)
        if head is not None:
            return head
        graph = None if with_imu else self._int8
        try:
            head = OnnxHead(self.model, with_imu, threads=torch.get_num_threads(),
                            cache_dir=self.onnx_cache, graph=graph)
            try:
                self._check_onnx(head, with_imu, exact=graph is None)
            except RuntimeError as e:
                if not head.cached:
                    raise
                log.warning("ONNX cache entry %s refused (%s); exporting again",
                            head.cache_path, e)
                head.forget()
                head = OnnxHead(self.model, with_imu, threads=torch.get_num_threads(),
                                cache_dir=self.onnx_cache)
                self._check_onnx(head, with_imu)
        except Exception as e:  # an optimisation: never fatal
            log.warning("models.runtime = onnxruntime: export or check failed (%s); "
                        "using torch%s", e, " in float32" if self._int8 is not None else "")
            self.runtime = "torch"
            if self._int8 is not None:
                self.precision, self._int8 = "float32", None
            return None
        self._onnx[with_imu] = head
        return head

    def _check_onnx(self, head: OnnxHead, with_imu: bool, exact: bool = True) -> None:
        """RuntimeError unless ``head`` gives the eager forward's output at batch 1 and 3
        (not ``exact``, the int8 graph: an output of the eager one's shape, finite;
        how close it tracks is the evaluator's to say)."""
        cfg = self.model.cfg
        rng = np.random.default_rng(0)
        img = rng.integers(0, 256, (3, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
        ren = rng.integers(0, 256, (3, cfg.in_h, cfg.in_w, 3), dtype=np.uint8)
        imu = rng.standard_normal((3, 6, cfg.imu_len)).astype(np.float32)
        for n in (1, 3):
            m = imu[:n] if with_imu else None
            eager = self._torch_call(img[:n], ren[:n], m, eager=True)
            out = head(img[:n], ren[:n], m)
            if not exact:
                if out.shape != eager.shape or not np.all(np.isfinite(out)):
                    raise RuntimeError(f"int8 graph gives {out.shape} (finite: "
                                       f"{bool(np.all(np.isfinite(out)))}) at batch {n}, "
                                       f"expected {eager.shape}")
                continue
            err = np.abs(out - eager).max()
            if not err <= _TRACE_TOL:
                raise RuntimeError(f"ONNX Runtime output differs by {err:.3g} at batch {n}")

    def _forward(self, a: torch.Tensor, b: torch.Tensor, m: torch.Tensor | None
                 ) -> torch.Tensor:
        if not self.trace:
            return self._run(a, b, m)
        with_imu = m is not None
        if with_imu not in self._traced:
            self._traced[with_imu] = self._make_trace(with_imu)
        f = self._traced[with_imu]
        if f is None:
            return self._run(a, b, m)
        return f(a, b, m) if with_imu else f(a, b)

    def __call__(self, img_t: np.ndarray, img_r: np.ndarray, imu: np.ndarray | None
                 ) -> np.ndarray:
        """img_t, img_r: (B, H, W, 3) uint8 RGB; imu: (B, 6, K) float32, (1, 6, K)
        (one window for all B crops: the inertial branch runs once), or None."""
        cfg = self.model.cfg
        expect = (cfg.in_h, cfg.in_w, 3)
        if img_t.ndim != 4 or tuple(img_t.shape[1:]) != expect or img_r.shape != img_t.shape:
            # the traced graph has no shape checks of its own: check here
            raise ValueError(f"images must be (B, {cfg.in_h}, {cfg.in_w}, 3), "
                             f"got {img_t.shape} and {img_r.shape}")
        if self.use_imu and imu is not None:
            shape = tuple(np.shape(imu))
            if len(shape) != 3 or shape[0] not in (1, img_t.shape[0]) \
                    or shape[1:] != (6, cfg.imu_len):
                raise ValueError(f"imu must be (B, 6, {cfg.imu_len}) with B={img_t.shape[0]}, "
                                 f"or (1, 6, {cfg.imu_len}) shared, got {shape}")
        m = imu if self.use_imu and imu is not None else None
        out = None
        if self.runtime == "onnxruntime":
            head = self._onnx_head(m is not None)
            if head is not None:
                out = head(img_t, img_r, m).astype(np.float64)
        if out is None:
            out = self._torch_call(img_t, img_r, m)
        pose, self._local.visibility = split_visibility(out)
        return pose

    def _torch_call(self, img_t: np.ndarray, img_r: np.ndarray, imu: np.ndarray | None,
                    eager: bool = False) -> np.ndarray:
        m = None
        with torch.inference_mode():
            a = torch.from_numpy(np.ascontiguousarray(img_t)).to(self.device)
            b = torch.from_numpy(np.ascontiguousarray(img_r)).to(self.device)
            a = a.permute(0, 3, 1, 2).float()
            b = b.permute(0, 3, 1, 2).float()
            if imu is not None:
                m = torch.from_numpy(np.asarray(imu, np.float32)).to(self.device)
            out = self.model(a, b, m) if eager else self._forward(a, b, m)
        return out.double().cpu().numpy()
