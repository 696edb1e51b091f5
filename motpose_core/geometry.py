"""Camera and pose geometry on numpy: IBB keypoints, projection, back-projection, box corners.

Conventions: camera optical frame (x right, y down, z forward), metres, R maps model to camera
coordinates (x_cam = R @ x_model + t), K is the 3x3 pinhole matrix in pixels.
The torch versions used inside the model live in `motpose_core.model.geometry`.
"""

from __future__ import annotations

import numpy as np

# The 12 edges of a box as pairs of corner indices (corner c has bits x=c&1, y=(c>>1)&1, z=(c>>2)&1).
BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (2, 3), (4, 5), (6, 7),  # along x
    (0, 2), (1, 3), (4, 6), (5, 7),  # along y
    (0, 4), (1, 5), (2, 6), (3, 7),  # along z
)
NUM_KEYPOINTS = 32
# (4, 3, 3) the half turns about the model axes (with the identity): a box's rotational symmetries
HALF_TURNS = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                       np.diag([-1.0, -1.0, 1.0])])


def box_corners(size: np.ndarray) -> np.ndarray:
    """(8, 3) corners of a centred box of extent `size` (3,)."""
    half = np.asarray(size, dtype=np.float64) / 2.0
    bits = np.array([[(c >> k) & 1 for k in range(3)] for c in range(8)], dtype=np.float64)
    return (bits * 2.0 - 1.0) * half


def ibb_keypoints(size: np.ndarray) -> np.ndarray:
    """(32, 3) interpolated-bounding-box points: 8 corners, 12 one-third points, 12 two-third points.

    Edge e runs corner_a -> point 8+e -> point 20+e -> corner_b.
    """
    corners = box_corners(size)
    a = corners[[e[0] for e in BOX_EDGES]]
    b = corners[[e[1] for e in BOX_EDGES]]
    return np.concatenate([corners, a + (b - a) / 3.0, a + 2.0 * (b - a) / 3.0], axis=0)


def ibb_edges() -> np.ndarray:
    """(12, 4) keypoint indices A, B, C, D in order along each box edge."""
    return np.array([[a, 8 + e, 20 + e, b] for e, (a, b) in enumerate(BOX_EDGES)], dtype=np.int64)


def keypoint_spread(points: np.ndarray) -> np.ndarray:
    """(M, n, 2) point sets -> (M,) mean distance of each set's points from their centroid."""
    points = np.asarray(points, dtype=np.float64)
    return np.linalg.norm(points - points.mean(axis=1, keepdims=True), axis=-1).mean(axis=-1)


def transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 3) model points to camera coordinates."""
    return points @ np.asarray(R).T + np.asarray(t).reshape(1, 3)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(n, 3) camera points to (n, 2) pixels. Points must lie in front of the camera (z > 0)."""
    uvw = points_cam @ np.asarray(K).T
    return uvw[:, :2] / uvw[:, 2:3]


def project_model(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(n, 3) model points under pose (R, t) to (n, 2) pixels."""
    return project(transform(points, R, t), K)


def backproject(u: float, v: float, z: float, K: np.ndarray) -> np.ndarray:
    """The camera point (3,) at depth z whose projection is pixel (u, v)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.array([z * (u - cx) / fx, z * (v - cy) / fy, z], dtype=np.float64)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K for an image resized by factors (sx, sy) (pixel-centre convention of OpenCV's resize)."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 1] *= sy
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K2


def centred_pinhole(f: float, image_size: tuple[int, int]) -> np.ndarray:
    """K (3, 3) of a pinhole camera with focal length `f` px and its principal point at the centre of
    an image of `image_size` (W, H): a model config's training camera (f_train, image_size)."""
    w, h = image_size
    f = float(f)
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def is_rotation(R: np.ndarray, tol: float = 1e-3) -> bool:
    """True when R is a proper 3x3 rotation matrix (orthonormal, det +1) within `tol`."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol)
