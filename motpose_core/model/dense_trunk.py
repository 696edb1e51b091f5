"""The network `motpose pretrain` trains: the detector's ResNet trunk and the dense head on a
stride-8 map (layer2 joined with the upsampled last stage, a one-level FPN), trained per pixel to the
class and the normalised object coordinates of `data.dense_targets`. Only the trunk is kept
(`body`, torchvision parameter names): `model.pretrained` loads it into MOTPose's backbone, our
stand-in for the ImageNet weights the paper starts from.
"""

from __future__ import annotations

import torch
from torch import nn

from motpose_core.model.backbone import ResNet, zero_init_residuals
from motpose_core.model.dense_head import DenseFPN


class DenseTrunk(nn.Module):
    """Normalised images (B, 3, H, W) -> class logits (B, h, w, C+1) and coordinates (B, h, w, 3) on
    the stride-8 grid (h, w) = (ceil(H / 8), ceil(W / 8))."""

    def __init__(self, backbone: str, norm: str, stages: int, num_classes: int) -> None:
        super().__init__()
        self.body = ResNet(backbone, norm, stages)
        if norm == "group":
            zero_init_residuals(self.body, skip_layer1=False)
        self.fpn = DenseFPN(self.body.stride8_channels, self.body.num_channels, num_classes)
        self.to(memory_format=torch.channels_last)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        last, fine = self.body.forward_with_stride8(images)  # (B, C, H/s, W/s), (B, C2, H/8, W/8)
        return self.fpn(fine, last)
