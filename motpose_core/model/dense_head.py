"""The dense head (a convergence aid, not in the paper): a class and normalised object coordinates
for every cell of a backbone feature map, trained by per-pixel targets from depth, mask_visib and
the ground-truth pose (`motpose_core.data.dense_targets`, the criterion's `loss_dense_cls` and
`loss_dense_coords`). The model builds it on one map with `ModelConfig.dense_stride` > 0 and runs it
only in training, so inference is the same network as without it.

`DenseFPN` is the head `motpose pretrain` trains beside the trunk: layer2 joined with the upsampled
last stage (a one-level FPN) under the same two convolutions. With `ModelConfig.roi_map: dense` the
detector runs it at inference too, and its RoI reader samples the geometry it predicts.

Two convolutions: 3x3 to `DENSE_HIDDEN` channels with ReLU, then 1x1 to C+1 class logits (last =
background) and 3 class-agnostic coordinates (each object's point divided by its half-extent, in
[-1, 1]). The hidden layer runs in the surrounding precision (bf16 under autocast) and
channels-last, as the backbone; the output layer in fp32 (`full_precision`), as the other heads.
The class logits start at the detection heads' prior: every object class at CLASS_PRIOR.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from motpose_core.model.heads import CLASS_PRIOR
from motpose_core.precision import full_precision

DENSE_HIDDEN = 128
COORD_DIMS = 3
FPN_WIDTH = 128  # channels of DenseFPN's joined stride-8 map
GEOMETRY_CHANNELS = COORD_DIMS + 1  # geometry_map: coordinates + foreground probability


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


class DenseFPN(nn.Module):
    """Layer2's map (M, C2, h8, w8) + the last stage's (M, C, h, w) -> class logits (M, h8, w8, C+1) and
    coordinates (M, h8, w8, 3) from their sum at FPN_WIDTH channels (the last stage upsampled)."""

    def __init__(self, fine_channels: int, last_channels: int, num_classes: int) -> None:
        super().__init__()
        self.lateral = nn.Conv2d(fine_channels, FPN_WIDTH, 1)
        self.top = nn.Conv2d(last_channels, FPN_WIDTH, 1)
        self.head = DenseHead(FPN_WIDTH, num_classes)
        self.to(memory_format=torch.channels_last)

    def forward(self, fine: torch.Tensor, last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        top = F.interpolate(self.top(last), size=fine.shape[-2:], mode="nearest")  # (M, FPN_WIDTH, h8, w8)
        return self.head(self.lateral(fine) + top)


def geometry_map(logits: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Dense outputs (M, h, w, C+1), (M, h, w, 3) -> the geometry the RoI reader samples, (M, 4, h, w):
    the normalised object coordinates and the probability that the cell is on an object, in fp32."""
    foreground = 1.0 - logits.float().softmax(-1)[..., -1:]  # (M, h, w, 1)
    return torch.cat([coords.float(), foreground], dim=-1).permute(0, 3, 1, 2)
