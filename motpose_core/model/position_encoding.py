"""Positional encodings: the 2-D sine encoding of the feature map (DETR) and the 1-D sinusoidal
relative frame encoding (RFE) of the temporal fusion modules.

Both are fixed functions (no parameters). The 2-D encoding has d/2 features per axis, positions
normalised to [0, 2*pi], temperature 10000; `box_sine_encoding` applies the same 1-D encoding
to each of a box's four normalised values (d/4 features each: query positions of query selection).
The RFE of offset k (0 = current frame, k = k frames
back) is [sin(k w_0), cos(k w_0), sin(k w_1), ...] with w_i = 10000^(-2i/d), dimension d.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class PositionEmbeddingSine(nn.Module):
    """(B, d, h, w) feature map -> (B, d, h, w) sine encoding (y features first, then x)."""

    def __init__(self, d_model: int, temperature: float = 10000.0, scale: float = 2 * math.pi) -> None:
        super().__init__()
        if d_model % 2:
            raise ValueError(f"d_model must be even for the sine encoding, got {d_model}")
        self.num_pos_feats = d_model // 2
        self.temperature = temperature
        self.scale = scale

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        b, _, h, w = features.shape
        eps = 1e-6
        y = torch.arange(1, h + 1, dtype=torch.float32, device=features.device)
        x = torch.arange(1, w + 1, dtype=torch.float32, device=features.device)
        y = y / (h + eps) * self.scale  # (h,)
        x = x / (w + eps) * self.scale  # (w,)
        dim_t = _wavelengths(self.num_pos_feats, self.temperature, features.device)
        pos_y = _interleave(y[:, None] / dim_t)  # (h, d/2)
        pos_x = _interleave(x[:, None] / dim_t)  # (w, d/2)
        pos = torch.cat([pos_y[:, None, :].expand(h, w, -1), pos_x[None, :, :].expand(h, w, -1)], dim=-1)
        return pos.permute(2, 0, 1)[None].expand(b, -1, -1, -1).to(features.dtype)  # (B, d, h, w)


def _wavelengths(count: int, temperature: float, device: torch.device) -> torch.Tensor:
    """(count,) divisors of the sine encodings: temperature^(2 floor(i / 2) / count), one per feature."""
    i = torch.arange(count, dtype=torch.float32, device=device)
    return temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / count)


def _interleave(angles: torch.Tensor) -> torch.Tensor:
    """(n, F) angles -> (n, F) with sin on even and cos on odd features (DETR's layout)."""
    return torch.stack([angles[:, 0::2].sin(), angles[:, 1::2].cos()], dim=2).flatten(1)


def relative_frame_encoding(offsets: torch.Tensor, dim: int) -> torch.Tensor:
    """(...) integer frame offsets -> (..., dim) 1-D sinusoidal encoding."""
    i = torch.arange(0, dim, 2, dtype=torch.float32, device=offsets.device)
    freq = torch.exp(-math.log(10000.0) * i / dim)  # (dim/2,)
    angles = offsets.to(torch.float32)[..., None] * freq  # (..., dim/2)
    return torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(-2)  # (..., dim)


def box_sine_encoding(boxes: torch.Tensor, dim: int, temperature: float = 10000.0) -> torch.Tensor:
    """(..., 4) normalised boxes (cx, cy, w, h) -> (..., dim) sine encoding, dim/4 features per value
    scaled to [0, 2*pi] as the feature-map encoding (sin on even, cos on odd features)."""
    if dim % 8:
        raise ValueError(f"the box sine encoding needs a dimension divisible by 8, got {dim}")
    per_value = dim // 4
    dim_t = _wavelengths(per_value, temperature, boxes.device)
    angles = boxes.float()[..., None] * (2 * math.pi) / dim_t  # (..., 4, dim/4)
    lead = angles.shape[:-2]
    return _interleave(angles.reshape(-1, per_value)).reshape(*lead, dim).to(boxes.dtype)
