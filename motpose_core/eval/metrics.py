"""Pose error metrics on numpy: ADD, ADD-S, ADD(-S) and the YCB-Video AUC (the VOCap rule).

Conventions: model points (n, 3) in metres, poses map model to camera (x_cam = R @ x + t), errors in
metres. ADD-S uses a KD-tree (scipy `cKDTree`), so large point sets never build an n x n matrix.
The AUC follows PoseCNN's YCB-Video evaluation (`VOCap`) exactly; see `vocap_auc`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from scipy.spatial import cKDTree

from motpose_core.geometry import transform


def add(points: np.ndarray, R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray,
        t_gt: np.ndarray) -> float:
    """ADD: mean distance between corresponding model points under the estimated and the true pose."""
    est = transform(points, R_est, t_est)  # (n, 3)
    gt = transform(points, R_gt, t_gt)  # (n, 3)
    return float(np.linalg.norm(est - gt, axis=1).mean())


def adds(points: np.ndarray, R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray,
         t_gt: np.ndarray) -> float:
    """ADD-S: mean over the true-pose points of the distance to the closest estimated-pose point.

    This is PoseCNN's direction (for each ground-truth point its nearest estimated point).
    """
    est = transform(points, R_est, t_est)  # (n, 3)
    gt = transform(points, R_gt, t_gt)  # (n, 3)
    dist, _ = cKDTree(est).query(gt, k=1)  # (n,)
    return float(np.mean(dist))


def add_s_or_add(points: np.ndarray, R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray,
                 t_gt: np.ndarray, symmetric: bool) -> float:
    """ADD(-S): ADD-S for a symmetric object, ADD for the rest."""
    metric = adds if symmetric else add
    return metric(points, R_est, t_est, R_gt, t_gt)


def vocap_auc(errors: Iterable[float], max_threshold: float = 0.1) -> float:
    """Area under the accuracy-threshold curve, in [0, 100], as PoseCNN's YCB-Video `VOCap`.

    `errors` holds one value per ground-truth instance, `inf` for a missed one. Errors above
    `max_threshold` are dropped from the curve but still count in n; the sorted errors d_1..d_m give
    the step curve with accuracy k/n after d_k; over each interval between consecutive distinct
    points of [0, d_1, ..., d_m, max_threshold] the accuracy at the interval's right end (made
    monotone; the last interval takes the accuracy after d_m) is integrated exactly and the area
    is normalised by `max_threshold`. No instance at all gives 0.
    """
    if max_threshold <= 0:
        raise ValueError(f"max_threshold must be positive, got {max_threshold}")
    err = np.asarray(list(errors) if not isinstance(errors, np.ndarray) else errors, dtype=np.float64).ravel()
    if np.isnan(err).any():
        raise ValueError("errors contain NaN; use inf for a missed instance")
    n = err.size
    kept = np.sort(err[err <= max_threshold])  # (m,) finite errors on the curve
    if kept.size == 0:
        return 0.0
    accuracy = np.arange(1, kept.size + 1, dtype=np.float64) / n  # (m,)
    mrec = np.concatenate([[0.0], kept, [max_threshold]])  # (m + 2,)
    mpre = np.maximum.accumulate(np.concatenate([[0.0], accuracy, [accuracy[-1]]]))  # (m + 2,)
    steps = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    area = np.sum((mrec[steps] - mrec[steps - 1]) * mpre[steps])
    return float(100.0 * area / max_threshold)


def accuracy_curve(errors: Iterable[float], thresholds: np.ndarray) -> np.ndarray:
    """Fraction of instances (misses count as failures) whose error is <= each threshold."""
    err = np.asarray(list(errors), dtype=np.float64).ravel()
    thresholds = np.asarray(thresholds, dtype=np.float64)
    if err.size == 0:
        return np.zeros_like(thresholds)
    return (err[None, :] <= thresholds[:, None]).mean(axis=1)
