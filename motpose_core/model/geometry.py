"""Differentiable geometry on torch tensors: 6-D rotations, projection, back-projection, cross-ratio.

Same conventions as the numpy `motpose_core.geometry` (camera optical frame, metres, pixels,
x_cam = R @ x_model + t); the IBB keypoint layout (corners 0..7, one-third points 8..19,
two-third points 20..31) comes from there.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from motpose_core import geometry as np_geometry

IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)  # the 6-D code of the identity rotation
CROSS_RATIO_SQ = (4.0 / 3.0) ** 2  # CR^2 of points at 0, 1/3, 2/3, 1 along a line


def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3), Zhou et al. 2019: columns x, y, z by Gram-Schmidt on a1, a2."""
    a1, a2 = x[..., 0:3], x[..., 3:6]
    col_x = F.normalize(a1, dim=-1, eps=1e-8)
    col_z = F.normalize(torch.cross(col_x, a2, dim=-1), dim=-1, eps=1e-8)
    col_y = torch.cross(col_z, col_x, dim=-1)
    return torch.stack([col_x, col_y, col_z], dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns, the inverse of `rot6d_to_matrix` on rotations."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def ibb_keypoints(size_m: torch.Tensor) -> torch.Tensor:
    """(..., 3) box extents in metres -> (..., 32, 3) IBB points in the model frame."""
    unit = torch.as_tensor(np_geometry.ibb_keypoints(np.ones(3)), dtype=size_m.dtype, device=size_m.device)
    return unit * size_m[..., None, :]


def transform(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(..., n, 3) model points with R (..., 3, 3), t (..., 3) -> (..., n, 3) camera points."""
    return points @ R.transpose(-1, -2) + t[..., None, :]


def project(points_cam: torch.Tensor, K: torch.Tensor, min_depth: float = 1e-6) -> torch.Tensor:
    """(..., n, 3) camera points with K (..., 3, 3) -> (..., n, 2) pixels (depth clamped at min_depth)."""
    uvw = points_cam @ K.transpose(-1, -2)
    return uvw[..., :2] / uvw[..., 2:3].clamp(min=min_depth)


def project_model(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(..., n, 3) model points under (R, t) -> (..., n, 2) pixels."""
    return project(transform(points, R, t), K)


def backproject(uv: torch.Tensor, z: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixels uv (..., 2) at depth z (...) with K (..., 3, 3) -> camera points (..., 3)."""
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    cx, cy = K[..., 0, 2], K[..., 1, 2]
    x = z * (uv[..., 0] - cx) / fx
    y = z * (uv[..., 1] - cy) / fy
    return torch.stack([x, y, z], dim=-1)


def mean_focal(K: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (...) (fx + fy) / 2, the focal length the depth scaling uses."""
    return 0.5 * (K[..., 0, 0] + K[..., 1, 1])


def cross_ratio_sq(keypoints: torch.Tensor) -> torch.Tensor:
    """(..., 32, 2) projected IBB points -> (..., 12) squared cross-ratio per box edge.

    For A, B, C, D in order along an edge, CR^2 = |AC|^2 |BD|^2 / (|BC|^2 |AD|^2), which equals
    `CROSS_RATIO_SQ` under any perspective projection.
    """
    edges = torch.as_tensor(np_geometry.ibb_edges(), device=keypoints.device)  # (12, 4)
    pts = keypoints[..., edges, :]  # (..., 12, 4, 2)
    a, b, c, d = pts.unbind(-2)

    def sq(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        return ((p - q) ** 2).sum(-1)

    return (sq(a, c) * sq(b, d)) / (sq(b, c) * sq(a, d)).clamp(min=1e-12)


def cell_centres(h: int, w: int, device: torch.device | None = None,
                 dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised centres of the cells of an h x w grid over the image: ys (h,), xs (w,)."""
    ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h
    xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w
    return ys, xs


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """logit(x) for x in [0, 1], clamped away from +-inf."""
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))
