"""Rotation diagnostics for the tools that ask why poses fail (`tools/research/query_errors.py`,
`tools/research/rotation_probe.py`, `motpose fit-roi-head`): the geodesic error, the error modulo a box's
half turns (the rotations a cuboid proxy looks the same under), their summary over a set of objects, and
the spread of a set of predicted rotations."""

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


def rotation_summary(full: np.ndarray, modulo: np.ndarray) -> dict[str, float]:
    """Per-object errors (M,) in full and modulo half turns (degrees, of the same rotations) -> their
    medians, the fraction under 30 deg modulo half turns, and the fraction whose half turn is right (the
    full error is the error modulo half turns: the identity is among `HALF_TURNS`, so the two are then
    the same number)."""
    return {"rotation_deg_modulo_half_turns": float(np.median(modulo)),
            "rotation_under_30_deg": float(np.mean(modulo < 30.0)),
            "rotation_deg": float(np.median(full)),
            "half_turn_right": float(np.mean(full - modulo < 1e-6))}


def rotation_spread_deg(R: np.ndarray) -> float:
    """(M, 3, 3) -> median angle (degrees) of the rotations from their chordal mean: near 0 when a
    model predicts about the same rotation for every object."""
    U, _, Vt = np.linalg.svd(R.mean(axis=0))
    mean = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return float(np.median(rotation_error_deg(R, np.broadcast_to(mean, R.shape))))
