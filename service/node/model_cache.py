"""Tracking networks by checkpoint path, loaded once and shared by every rig.

A model id (``InitRequest.model``) is looked up in ``[models.named]``; no id means
``models.default``. Each checkpoint is read with
:func:`vipose.service.vision.network.load_checkpoint` (weights only, validated),
optionally BatchNorm-folded, and wrapped in a
:class:`~vipose.service.vision.refiner.NetworkPredictor` (ONNX exports cached in
``onnx_cache``: the service's ``<state_dir>/onnx``). Inference on one
predictor from several rig threads at once is safe: the eval-mode network has
no state that a forward pass mutates, and the visible shares a visibility head
predicts are kept per calling thread.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vipose.service.vision.network import CheckpointError, fold_batchnorm, load_checkpoint
from vipose.service.vision.refiner import NetworkPredictor
from vipose.service.vision.runtime import Int8GraphError, read_int8_graph

from .config import ModelsConfig

__all__ = ["LoadedNet", "ModelCache", "ModelError"]

log = logging.getLogger(__name__)


class ModelError(ValueError):
    """A model that cannot be used: unknown id, missing or invalid checkpoint."""


@dataclass(frozen=True)
class LoadedNet:
    """A network ready for the tracker.

    Attributes:
        path: the checkpoint's path (the cache key).
        predict: ``predict(img_t, img_r, imu) -> (B, 6)``.
        net_hw: (height, width) of the network's input crops, pixels.
        meta: the checkpoint's meta (preset, training command, metrics, ...).
    """

    path: str
    predict: NetworkPredictor
    net_hw: tuple[int, int]
    meta: dict[str, Any]

    @property
    def preset(self) -> str:
        """The network preset (lite, paper, ...)."""
        return str(self.meta.get("preset", "unknown"))


class ModelCache:
    """Networks by path (see the module docstring). Thread-safe."""

    def __init__(self, config: ModelsConfig, onnx_cache: Path | None = None) -> None:
        self.config = config
        self.onnx_cache = onnx_cache
        self._nets: dict[str, LoadedNet] = {}
        self._lock = threading.Lock()

    def resolve(self, model_id: str | None) -> str:
        """Checkpoint path of a model id (None: the default). Raises ModelError."""
        if model_id is None or model_id == "default":
            return self.config.default_path
        path = self.config.named.get(model_id)
        if path is None:
            known = ", ".join(["default", *sorted(self.config.named)])
            raise ModelError(f"unknown model {model_id!r}; known: {known} "
                             "(add it to [models.named] in the service config)")
        return path

    def get(self, path: str) -> LoadedNet:
        """The network of checkpoint ``path``, loading it on first use. Raises ModelError."""
        with self._lock:
            # Loading under the lock: two inits naming a new model load it once.
            net = self._nets.get(path)
            if net is None:
                net = self._nets[path] = self._load(path)
            return net

    def loaded(self) -> list[str]:
        """Paths loaded so far."""
        with self._lock:
            return list(self._nets)

    def _int8_graph(self, path: Path) -> bytes | None:
        """The checkpoint's int8 graph when ``models.precision = "int8"`` (None, logged,
        when it is missing or made from other weights: the predictor runs float32)."""
        if self.config.precision != "int8":
            return None
        try:
            return read_int8_graph(path)
        except Int8GraphError as e:
            log.warning("models.precision = int8: %s", e)
            return None

    def _load(self, path: str) -> LoadedNet:
        p = Path(path)
        if not p.is_file():
            raise ModelError(
                f"model checkpoint {p} not found. Train one (scripts/ holds the command of the "
                "shipped lite weights: vipose-train --out service/weights/lite.pt ...) or point "
                "models.default / [models.named] in the service config at an existing .pt")
        try:
            model, meta = load_checkpoint(p)
        except (CheckpointError, OSError) as e:
            raise ModelError(f"model checkpoint {p} cannot be used: {e}") from None
        if self.config.fold_batchnorm:
            model = fold_batchnorm(model)
        predictor = NetworkPredictor(model, use_imu=self.config.use_imu,
                                     trace=self.config.trace, precision=self.config.precision,
                                     runtime=self.config.runtime, onnx_cache=self.onnx_cache,
                                     int8_graph=self._int8_graph(p))
        t0 = time.perf_counter()
        predictor.prepare()  # here, not on the first frame (it takes ~1 s)
        hw = meta.get("input_hw") or [model.cfg.in_h, model.cfg.in_w]
        net = LoadedNet(str(p), predictor, (int(hw[0]), int(hw[1])), meta)
        how = {"onnxruntime": "onnxruntime", "torch": "torch traced"}[predictor.runtime] \
            if predictor.traced else "torch eager"
        if predictor.onnx_cached:
            how += " (cached export)"
        log.info("model loaded: %s (preset %s, input %dx%d, imu %s, %s, %s, %.0f ms)",
                 p, net.preset, net.net_hw[1], net.net_hw[0],
                 "on" if self.config.use_imu else "off", how, predictor.precision,
                 1e3 * (time.perf_counter() - t0))
        return net
