"""The keypoint reader: each object's keypoints read off the RoI map inside its box (a convergence aid).

Not in the paper. In the detector the keypoint MLP reads the object embedding that the class and box
heads share (with `roi_features`, the RoI patch reaches it only as an offset of that embedding), and
its keypoints stayed collapsed at the box centre in every A/B. A reader of the patch alone, fitted on
true boxes with as many samples, read unseen objects' keypoints (docs/EXPERIMENTS.md, 2026-12-20:
trunk_probe). `KeypointReader` is that reader inside the detector: it samples the same S x S grid as
`motpose_core.model.roi` inside each query's predicted box (no gradient through the box) on the map
`roi_map` names, and an MLP of the patch gives 32 (x, y) offsets in units of the box's size that
are added to the keypoint head's (`keypoints_in_box`). Only what trains the keypoints trains it. Its
last layer starts at zero, so a new model starts as the one without.
"""

from __future__ import annotations

import torch
from torch import nn

from motpose_core.model.heads import MLP, NUM_KEYPOINTS
from motpose_core.model.roi import GRID, REDUCED_CHANNELS, sample_patches

HIDDEN = 256  # the MLP's width (the probe's)


class KeypointReader(nn.Module):
    """RoI map (M, C, h8, w8) + boxes (L, M, N, 4) cxcywh normalised -> (L, M, N, 32, 2) keypoint
    offsets in units of each box's width and height."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(in_channels, REDUCED_CHANNELS, kernel_size=1)
        self.mlp = MLP(REDUCED_CHANNELS * GRID * GRID, HIDDEN, NUM_KEYPOINTS * 2, 3)
        self.mlp.zero_last()

    def forward(self, fine: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        patches = sample_patches(self.reduce(fine), boxes)  # (L, M, N, R, S, S)
        return self.mlp(patches.flatten(3)).unflatten(-1, (NUM_KEYPOINTS, 2))
