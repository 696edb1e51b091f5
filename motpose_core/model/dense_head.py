"""The dense head (a convergence aid, not in the paper): a class and normalised object coordinates
for every cell of a backbone feature map, trained by per-pixel targets from depth, mask_visib and
the ground-truth pose (`motpose_core.data.dense_targets`, the criterion's `loss_dense_cls` and
`loss_dense_coords`). The model builds it only with `ModelConfig.dense_stride` > 0 and runs it only
in training, so inference is the same network as without it.

Two convolutions: 3x3 to `DENSE_HIDDEN` channels with ReLU, then 1x1 to C+1 class logits (last =
background) and 3 class-agnostic coordinates (each object's point divided by its half-extent, in
[-1, 1]). The hidden layer runs in the surrounding precision (bf16 under autocast) and
channels-last, as the backbone; the output layer in fp32 (`full_precision`), as the other heads.
The class logits start at the detection heads' prior: every object class at CLASS_PRIOR.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from motpose_core.model.heads import CLASS_PRIOR
from motpose_core.precision import full_precision

DENSE_HIDDEN = 128
COORD_DIMS = 3


class DenseHead(nn.Module):
    """Feature map (M, C_in, h, w) -> class logits (M, h, w, C+1) and coordinates (M, h, w, 3)."""

    def __init__(self, in_channels: int, num_classes: int, hidden: int = DENSE_HIDDEN) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.hidden = nn.Conv2d(in_channels, hidden, 3, padding=1)
        self.output = nn.Conv2d(hidden, num_classes + 1 + COORD_DIMS, 1)
        prior = min(CLASS_PRIOR, 0.5 / num_classes)
        with torch.no_grad():
            self.output.bias[:num_classes].fill_(math.log(prior))
            self.output.bias[num_classes] = math.log(1.0 - prior * num_classes)
            self.output.bias[num_classes + 1:].zero_()
        self.to(memory_format=torch.channels_last)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._outputs(torch.relu(self.hidden(features)))  # (M, hidden, h, w)

    @full_precision
    def _outputs(self, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.output(hidden).permute(0, 2, 3, 1)  # (M, h, w, C+1+3)
        return out[..., :self.num_classes + 1], out[..., self.num_classes + 1:]
