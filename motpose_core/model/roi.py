"""Per-object RoI features: what each query's box looks like on the stride-8 map (a convergence aid).

Not in the paper. The decoder's cross-attention pools image cells into one vector per object, so the
layout inside the object (which way its stripes run, which face carries the mark) reaches the heads
only as far as attention keeps it. `RoIFeatures` samples a fixed S x S grid of layer2's stride-8 map
inside every query's box (enlarged by `CONTEXT`, bilinear, `torch.nn.functional.grid_sample`; the
boxes carry no gradient, as in two-stage detectors), flattens it in order and adds an MLP of it to
the query's embedding. The MLP's last layer starts at zero, so a new model starts as the one without.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from motpose_core.model.heads import MLP

GRID = 7  # S: samples per box side
CONTEXT = 1.25  # the sampled square is the box enlarged by this factor about its centre
REDUCED_CHANNELS = 32  # the stride-8 map is reduced to this many channels before sampling


def box_grid(boxes: torch.Tensor) -> torch.Tensor:
    """Boxes (..., 4) cxcywh in [0, 1] -> the S x S sampling points inside each box enlarged by
    CONTEXT, (..., S, S, 2) as (x, y) in grid_sample's [-1, 1]."""
    steps = (torch.arange(GRID, dtype=boxes.dtype, device=boxes.device) + 0.5) / GRID - 0.5  # (S,)
    centre, size = boxes[..., None, None, :2], boxes[..., None, None, 2:] * CONTEXT  # (..., 1, 1, 2)
    ys, xs = torch.meshgrid(steps, steps, indexing="ij")  # (S, S) each
    offsets = torch.stack([xs, ys], dim=-1)  # (S, S, 2)
    return 2.0 * (centre + offsets * size) - 1.0


def sample_patches(reduced: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """A reduced stride-8 map (M, R, h8, w8) and boxes (L, M, N, 4) -> the S x S patches inside the
    boxes (`box_grid`; no gradient through the boxes), (L, M, N, R, S, S)."""
    layers, m, n = boxes.shape[:3]
    grid = box_grid(boxes.detach().float())  # (L, M, N, S, S, 2)
    grid = grid.permute(1, 0, 2, 3, 4, 5).reshape(m, layers * n * GRID, GRID, 2)  # (M, L*N*S, S, 2)
    patches = F.grid_sample(reduced, grid.to(reduced.dtype), mode="bilinear",
                            padding_mode="zeros", align_corners=False)  # (M, R, L*N*S, S)
    patches = patches.unflatten(2, (layers, n, GRID))  # (M, R, L, N, S, S)
    return patches.permute(2, 0, 3, 1, 4, 5)


def displaced_boxes(boxes: torch.Tensor, sigma: float,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """True boxes (..., 4) cxcywh -> boxes as a detector's: centres moved by sigma x size, sides
    scaled by exp(sigma x N(0, 1)); sigma 0 returns them unchanged."""
    if sigma == 0:
        return boxes
    noise = torch.randn(boxes.shape, generator=generator, device=boxes.device, dtype=boxes.dtype) * sigma
    centre = boxes[..., :2] + noise[..., :2] * boxes[..., 2:]
    return torch.cat([centre, boxes[..., 2:] * noise[..., 2:].exp()], dim=-1)


class RoIFeatures(nn.Module):
    """Stride-8 map (M, C2, h8, w8) + boxes (L, M, N, 4) cxcywh normalised -> (L, M, N, d) offsets."""

    def __init__(self, in_channels: int, d_model: int) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(in_channels, REDUCED_CHANNELS, kernel_size=1)
        self.embed = MLP(REDUCED_CHANNELS * GRID * GRID, d_model, d_model, 2)
        self.embed.zero_last()

    def sample(self, fine: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        """(M, C2, h8, w8), boxes (L, M, N, 4) -> reduced-channel patches (L, M, N, R, S, S)."""
        return sample_patches(self.reduce(fine), boxes)

    def forward(self, fine: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        return self.embed(self.sample(fine, boxes).flatten(3))  # (L, M, N, d)
