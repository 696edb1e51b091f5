"""Pose from the predicted IBB keypoints by PnP (OpenCV), the alternative to the regressed pose.

EPnP on the 32 keypoints (pixels) against the object's IBB points (from its box size in the
catalogue), refined by Levenberg-Marquardt. When PnP fails (no solution, not finite, behind the
camera) the regressed pose is kept and the detection says so (`pnp_failed`).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from motpose_core import geometry
from motpose_core.catalog import ObjectCatalog
from motpose_core.model.postprocess import Detection


def solve_pnp(keypoints_px: np.ndarray, size_m: np.ndarray,
              K: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(32, 2) pixels + box extents (3,) m + K -> (R (3, 3), t (3,) m), or None when PnP fails."""
    image_pts = np.asarray(keypoints_px, dtype=np.float64).reshape(-1, 1, 2)
    object_pts = geometry.ibb_keypoints(np.asarray(size_m, dtype=np.float64)).reshape(-1, 1, 3)
    K = np.asarray(K, dtype=np.float64)
    if not np.all(np.isfinite(image_pts)) or np.any(np.asarray(size_m) <= 0):
        return None
    try:
        ok, rvec, tvec = cv2.solvePnP(object_pts, image_pts, K, None, flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        return None
    return refined_pose(object_pts, image_pts, K, rvec, tvec) if ok else None


def refined_pose(object_pts: np.ndarray, image_pts: np.ndarray, K: np.ndarray, rvec: np.ndarray,
                 tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """A first pose (Rodrigues rvec (3, 1), tvec (3, 1)) of object points (n, 1, 3) seen at pixels
    (n, 1, 2) through K, refined by Levenberg-Marquardt -> (R (3, 3), t (3,) m), or None when the
    refinement fails or its pose is not finite, not a rotation or behind the camera."""
    try:
        rvec, tvec = cv2.solvePnPRefineLM(object_pts, image_pts, K, None, rvec, tvec)
    except cv2.error:
        return None
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > 0 and geometry.is_rotation(R)):
        return None
    return R, t


def apply_pnp(detections: list[Detection], K: np.ndarray, catalog: ObjectCatalog) -> list[Detection]:
    """Detections with R, t from PnP on their keypoints (K for the keypoints' pixels)."""
    out = []
    for det in detections:
        pose = solve_pnp(det.keypoints, catalog[det.obj_id].size_m, K)
        if pose is None:
            out.append(dataclasses.replace(det, pose_source="regressed", pnp_failed=True))
        else:
            out.append(dataclasses.replace(det, R=pose[0], t=pose[1], pose_source="pnp", pnp_failed=False))
    return out
