"""Rotation diagnostics for the tools that ask why poses fail (`tools/research/query_errors.py`,
`tools/research/rotation_probe.py`): the geodesic error, the error modulo a box's half turns (the rotations
a cuboid proxy looks the same under), and the spread of a set of predicted rotations."""

from __future__ import annotations

import numpy as np

from motpose_core.geometry import HALF_TURNS


def rotation_error_deg(R: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """(M, 3, 3) x (M, 3, 3) -> (M,) geodesic angle between the rotations, degrees."""
    cos = (np.einsum("mij,mij->m", R, R_gt) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rotation_error_modulo_half_turns_deg(R: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """(M, 3, 3) x (M, 3, 3) -> (M,) the smallest error against R_gt turned by any of HALF_TURNS;
    a uniformly random rotation's median is about 79 degrees."""
    return np.min([rotation_error_deg(R, R_gt @ s) for s in HALF_TURNS], axis=0)


def rotation_spread_deg(R: np.ndarray) -> float:
    """(M, 3, 3) -> median angle (degrees) of the rotations from their chordal mean: near 0 when a
    model predicts about the same rotation for every object."""
    U, _, Vt = np.linalg.svd(R.mean(axis=0))
    mean = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return float(np.median(rotation_error_deg(R, np.broadcast_to(mean, R.shape))))
