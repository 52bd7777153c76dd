"""Pose accuracy metrics: ADD, ADD-S and their AUC, computed the YCB-Video way.

- ADD  = mean_x |(R x + t) - (R~ x + t~)|                      (metres)
- ADD-S = mean_x1 min_x2 |(R x1 + t) - (R~ x2 + t~)|            (metres)
  over a fixed sample of model points ``x`` in the object frame.
- AUC: area under the accuracy-threshold curve for thresholds 0 ... 10 cm, as
  the YCB-Video toolbox computes it (VOC-style step integration, scaled to
  0-100). Errors above the maximum threshold are misses: they stay in the
  denominator. The VOC step takes each recall step at its right end, so it is
  slightly above the exact integral of the step curve (:func:`accuracy_curve`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "AUC_MAX_THRESHOLD",
    "accuracy_curve",
    "add_error",
    "adds_error",
    "auc",
    "auc_table",
]

AUC_MAX_THRESHOLD = 0.10  # metres (10 cm), the YCB-Video toolbox's


def _transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def add_error(points: np.ndarray, T_gt: np.ndarray, T_est: np.ndarray) -> float:
    """ADD (metres): mean distance between model points under the two poses."""
    diff = _transform(points, T_gt) - _transform(points, T_est)
    return float(np.linalg.norm(diff, axis=1).mean())


def adds_error(points: np.ndarray, T_gt: np.ndarray, T_est: np.ndarray) -> float:
    """ADD-S (metres): mean distance from each ground-truth-posed point to the
    closest estimate-posed point (symmetric objects score by shape alone).
    Never above :func:`add_error` for the same inputs."""
    est = _transform(points, T_est)
    d, _ = cKDTree(est).query(_transform(points, T_gt), k=1)
    return float(np.mean(d))


def auc(errors: np.ndarray, max_threshold: float = AUC_MAX_THRESHOLD) -> float:
    """AUC (0-100) of the accuracy-threshold curve, the YCB-Video toolbox's way.

    Sort the errors; accuracy at the i-th smallest is ``i / n``; errors above
    ``max_threshold`` are misses (they count in ``n``, never as hits); integrate
    the running maximum of accuracy over recall steps (VOC AP style), padded
    with 0 at the start and ``max_threshold`` at the end, normalised by
    ``max_threshold``. Non-finite errors count as misses. Empty input -> 0.
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    n = len(e)
    if n == 0:
        return 0.0
    e = np.where(np.isfinite(e) & (e <= max_threshold), e, np.inf)
    d = np.sort(e)
    acc = np.arange(1, n + 1, dtype=np.float64) / n
    keep = np.isfinite(d)
    rec, prec = d[keep], acc[keep]
    if len(rec) == 0:
        return 0.0
    mrec = np.concatenate([[0.0], rec, [max_threshold]])
    mpre = np.concatenate([[0.0], prec, [prec[-1]]])
    mpre = np.maximum.accumulate(mpre)
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold * 100.0)


def accuracy_curve(
    errors: np.ndarray, max_threshold: float = AUC_MAX_THRESHOLD, n: int = 101
) -> tuple[np.ndarray, np.ndarray]:
    """(thresholds in metres, fraction of errors <= threshold) for plotting."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    thr = np.linspace(0.0, max_threshold, n)
    if len(e) == 0:
        return thr, np.zeros(n)
    e = np.where(np.isfinite(e), e, np.inf)
    return thr, (e[None, :] <= thr[:, None]).mean(axis=1)


def auc_table(
    errors_by_object: Mapping[str, np.ndarray], max_threshold: float = AUC_MAX_THRESHOLD
) -> dict[str, float]:
    """AUC per object and ``"pooled"`` (the AUC of all errors together, as the
    paper's "ALL" row). An object named ``"pooled"`` is rejected."""
    if "pooled" in errors_by_object:
        raise ValueError("'pooled' is reserved for the pooled row")
    out = {k: auc(v, max_threshold) for k, v in errors_by_object.items()}
    allv = [np.asarray(v, dtype=np.float64).reshape(-1) for v in errors_by_object.values()]
    out["pooled"] = auc(np.concatenate(allv) if allv else np.zeros(0), max_threshold)
    return out
