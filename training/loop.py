"""Training VIPose: the paper's two stages, on CPU or CUDA, resumable.

- Stage 1 (visual): visual branch + the visual-only output head on pairs that
  are 7/8 synthetic (:class:`.pairs.PairSampler`, rendered on the fly) and 1/8
  recorded (:class:`.recorded_pairs.RecordedPairs`). The inertial branch, when
  asked, is pre-trained first on IMU windows from the recordings for a
  RoNIN-like target (the mean camera velocity over the window, gravity-aligned
  frame), since no RoNIN weights can be downloaded.
- Stage 2 (joint): visual + inertial + a fresh fused head, recorded pairs only
  (synthetic pairs have no IMU); the paper's learning rates: 1e-4 -> 1e-5 for
  the branches and 1e-3 -> 1e-4 for the head, cosine-annealed per epoch.

Data is generated on the fly (fresh renders every step) rather than cached:
50k cached pairs at 120x160 take about 5.7 GB, and diversity is
what a small model trained for minutes lacks most. Rendering runs in a
DataLoader worker process, so that it overlaps the optimiser step.

An "epoch" here is ``epoch_samples`` pairs (default 8,533: the paper's training
set size), so the per-epoch cosine schedules keep their meaning.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vipose.service.vision.network import (
    NetConfig,
    VIPoseNet,
    load_checkpoint,
    pose_loss,
    save_checkpoint,
)

log = logging.getLogger("vipose.train")

__all__ = ["StageConfig", "TrainConfig", "batch_to_torch", "run_stage", "train_visibility",
           "visibility_metrics"]


@dataclass(frozen=True)
class StageConfig:
    """One training stage. Learning rates follow a per-epoch cosine from ``lr`` to
    ``lr_end`` (branches) and ``head_lr`` to ``head_lr_end`` (output head)."""

    name: str  # "visual" or "joint"
    epochs: int
    lr: float
    lr_end: float
    head_lr: float
    head_lr_end: float
    synthetic_fraction: float  # of each batch
    max_minutes: float | None = None  # wall-clock cap for the stage
    # Joint stage only (beyond the paper): weight of the visual head's loss on the
    # same pairs, so that training the shared visual branch for the fused head does
    # not erode the visual head (used for camera-only frames). 0 = the paper.
    visual_weight: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (stored in the checkpoint)."""

    net: dict
    stages: tuple[StageConfig, ...]
    batch: int = 64
    epoch_samples: int = 8533
    optimizer: str = "sgd"  # the paper's; "adam" learns faster on CPU budgets
    momentum: float = 0.9
    weight_decay: float = 1e-4
    seed: int = 0
    threads: int = 2
    val_every: int = 200  # steps
    checkpoint_every_s: float = 120.0
    objects: tuple[str, ...] = ()
    recordings: tuple[str, ...] = ()
    command: str = ""

    def to_json(self) -> dict[str, Any]:
        """JSON-able form."""
        d = asdict(self)
        d["stages"] = [asdict(s) for s in self.stages]
        return d


def paper_stages(max_minutes: tuple[float | None, float | None] = (None, None)
                 ) -> tuple[StageConfig, StageConfig]:
    """The paper's schedule: 30 epochs stage 1 (lr 1e-3 -> 1e-4), 20 epochs
    stage 2 (branches 1e-4 -> 1e-5, fresh head 1e-3 -> 1e-4)."""
    return (
        StageConfig("visual", 30, 1e-3, 1e-4, 1e-3, 1e-4, 7 / 8, max_minutes[0]),
        StageConfig("joint", 20, 1e-4, 1e-5, 1e-3, 1e-4, 0.0, max_minutes[1]),
    )


def batch_to_torch(batch: dict[str, np.ndarray], device: torch.device
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Numpy batch (img_t, img_r uint8 (B,H,W,3), imu (B,6,K), label (B,6)) ->
    float tensors (B,3,H,W) in [0, 255], imu, label."""
    def img(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device).permute(0, 3, 1, 2).float()

    imu = batch.get("imu")
    return (img(batch["img_t"]), img(batch["img_r"]),
            None if imu is None else torch.from_numpy(np.asarray(imu, np.float32)).to(device),
            torch.from_numpy(np.asarray(batch["label"], np.float32)).to(device))


def _cosine(lr0: float, lr1: float, epoch_float: float, epochs: int) -> float:
    """Cosine annealing from lr0 to lr1 over ``epochs`` (stepped per epoch, as the paper)."""
    e = min(math.floor(epoch_float), max(epochs - 1, 0))
    return lr1 + 0.5 * (lr0 - lr1) * (1 + math.cos(math.pi * e / max(epochs - 1, 1)))


@dataclass
class StageState:
    """Progress of a stage, checkpointed for resuming."""

    samples: int = 0
    steps: int = 0
    history: list[dict] = field(default_factory=list)


def _param_groups(model: VIPoseNet, stage: StageConfig) -> list[dict]:
    if stage.name == "visual":
        branches = list(model.visual.parameters())
        head = list(model.head_visual.parameters())
    else:
        branches = list(model.visual.parameters()) + list(model.inertial.parameters())
        head = list(model.head_fused.parameters())
        if stage.visual_weight > 0:
            head += list(model.head_visual.parameters())
    return [{"params": branches, "lr": stage.lr, "role": "branches"},
            {"params": head, "lr": stage.head_lr, "role": "head"}]


def run_stage(
    model: VIPoseNet,
    stage: StageConfig,
    cfg: TrainConfig,
    batches: Iterator[dict[str, np.ndarray]],
    device: torch.device,
    ckpt_path: Path,
    meta: dict[str, Any],
    validate: Callable[[VIPoseNet], dict[str, float]] | None = None,
    state: StageState | None = None,
    optimizer_state: dict | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
) -> StageState:
    """Train ``model`` for one stage on ``batches`` (each of ``cfg.batch`` pairs).

    Saves ``ckpt_path`` every ``checkpoint_every_s`` and at the end, with the
    optimiser and stage progress, so a killed run resumes where it stopped.
    """
    state = state or StageState()
    groups = _param_groups(model, stage)
    if cfg.optimizer == "sgd":
        opt: torch.optim.Optimizer = torch.optim.SGD(
            groups, lr=stage.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    elif cfg.optimizer == "adam":
        opt = torch.optim.Adam(groups, lr=stage.lr, weight_decay=cfg.weight_decay)
    else:
        raise ValueError(f"unknown optimizer {cfg.optimizer!r}")
    if optimizer_state:
        opt.load_state_dict(optimizer_state)
    use_imu = stage.name == "joint"
    total = stage.epochs * cfg.epoch_samples
    t_start = time.monotonic()
    t_ckpt = t_start
    model.train()
    # the inertial branch is frozen in stage 1: keep its BatchNorm statistics too
    if not use_imu:
        model.inertial.eval()
    while state.samples < total:
        if stage.max_minutes is not None and time.monotonic() - t_start > 60 * stage.max_minutes:
            log.info("stage %s: time cap of %.1f min reached at %d samples", stage.name,
                     stage.max_minutes, state.samples)
            break
        ep = state.samples / cfg.epoch_samples
        for g in opt.param_groups:
            if g["role"] == "branches":
                g["lr"] = _cosine(stage.lr, stage.lr_end, ep, stage.epochs)
            else:
                g["lr"] = _cosine(stage.head_lr, stage.head_lr_end, ep, stage.epochs)
        batch = next(batches)
        img_t, img_r, imu, label = batch_to_torch(batch, device)
        feat = model.visual(img_t, img_r)
        pred = model.from_features(feat, imu if use_imu else None)
        loss, parts = pose_loss(pred, label, model.cfg)
        if use_imu and stage.visual_weight > 0:
            loss_v, _ = pose_loss(model.from_features(feat, None), label, model.cfg)
            loss = loss + stage.visual_weight * loss_v
            parts = {**parts, "visual": loss_v.detach()}
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        state.samples += len(label)
        state.steps += 1
        rec = {"step": state.steps, "samples": state.samples, "loss": float(loss.detach()),
               **{k: float(v) for k, v in parts.items()},
               "lr": opt.param_groups[0]["lr"], "t": round(time.monotonic() - t_start, 1)}
        if validate is not None and state.steps % cfg.val_every == 0:
            model.eval()
            rec["val"] = validate(model)
            model.train()
            if not use_imu:
                model.inertial.eval()
            log.info("stage %s step %d: %s", stage.name, state.steps, json.dumps(rec["val"]))
        if state.steps % 20 == 0 or "val" in rec:
            state.history.append(rec)
        if progress:
            progress(state.samples, total, rec)
        if time.monotonic() - t_ckpt > cfg.checkpoint_every_s:
            _save(ckpt_path, model, meta, stage, state, opt)
            t_ckpt = time.monotonic()
    _save(ckpt_path, model, meta, stage, state, opt, done=True)
    return state


def visibility_metrics(prob: np.ndarray, target: np.ndarray, threshold: float = 0.25
                       ) -> dict[str, float | None]:
    """How well predicted visible shares ``prob`` match the true ones ``target``
    (both (N,), 0-1): mean absolute error, and the recall / precision of "under
    ``threshold`` visible" (the frames a gate would hold). None where undefined
    (no such pairs), so that the reports stay valid JSON."""
    prob = np.asarray(prob, np.float64)
    target = np.asarray(target, np.float64)
    low_t, low_p = target < threshold, prob < threshold
    hits = float(np.sum(low_t & low_p))
    return {"mae": float(np.mean(np.abs(prob - target))) if len(prob) else None,
            "low_recall": hits / low_t.sum() if low_t.any() else None,
            "low_precision": hits / low_p.sum() if low_p.any() else None,
            "low_share": float(low_t.mean()) if len(prob) else None}


def train_visibility(model: VIPoseNet, batches: Iterator[dict[str, np.ndarray]],
                     device: torch.device, minutes: float, lr: float = 1e-3,
                     validate: Callable[[VIPoseNet], dict[str, float | None]] | None = None,
                     val_every: int = 100, max_samples: int | None = None,
                     progress: Callable[[int, dict], None] | None = None) -> dict[str, Any]:
    """Train only the visibility head (``model.head_vis``) for ``minutes`` of wall
    clock (or until ``max_samples`` pairs): binary cross-entropy of its logit
    against each pair's true visible share (``batch["visible_fraction"]``), on the
    frozen visual branch's features (eval mode: its BatchNorm statistics
    untouched), Adam at ``lr``. The poses the model predicts do not change.
    Returns the run's record (samples, steps, history)."""
    if not model.cfg.visibility_head:
        raise ValueError("the model has no visibility head (add_visibility_head)")
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    params = list(model.head_vis.parameters())
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=lr)
    samples = steps = 0
    history: list[dict] = []
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < 60 * minutes and (max_samples is None
                                                        or samples < max_samples):
            batch = next(batches)
            img_t, img_r, _, _ = batch_to_torch(batch, device)
            target = torch.from_numpy(np.asarray(batch["visible_fraction"], np.float32)
                                      ).to(device).clamp(0, 1)
            with torch.no_grad():
                feat = model.visual(img_t, img_r)
            logit = model.head_vis(feat).squeeze(1)
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            samples += len(target)
            steps += 1
            rec: dict[str, Any] = {"step": steps, "samples": samples,
                                   "loss": float(loss.detach()),
                                   "t": round(time.monotonic() - t0, 1)}
            if validate is not None and steps % val_every == 0:
                rec["val"] = validate(model)
                log.info("visibility step %d: %s", steps, json.dumps(rec["val"]))
            if steps % 20 == 0 or "val" in rec:
                history.append(rec)
            if progress:
                progress(samples, rec)
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    return {"samples": samples, "steps": steps, "minutes": round((time.monotonic() - t0) / 60, 2),
            "history": history[-200:]}


def _save(path: Path, model: VIPoseNet, meta: dict, stage: StageConfig, state: StageState,
          opt: torch.optim.Optimizer, done: bool = False) -> None:
    m = dict(meta)
    m["stage"] = stage.name
    m["stage_done"] = done
    m["stage_progress"] = {"samples": state.samples, "steps": state.steps}
    m["history"] = state.history[-500:]
    save_checkpoint(path, model, m)
    torch.save(opt.state_dict(), str(path) + ".optim")


def load_for_resume(path: Path) -> tuple[VIPoseNet, dict, dict | None]:
    """Model, meta and optimiser state of a checkpoint written by :func:`run_stage`."""
    model, meta = load_checkpoint(path)
    opt_path = Path(str(path) + ".optim")
    opt_state = torch.load(opt_path, weights_only=True) if opt_path.exists() else None
    return model, meta, opt_state


def new_model(net: dict) -> VIPoseNet:
    """A freshly initialised network from a config dict."""
    return VIPoseNet(NetConfig.from_dict(net))
