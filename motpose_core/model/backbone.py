"""ResNet backbone (18 / 34 / 50) with torchvision's module and parameter names, as in DETR.

torchvision is not a dependency; the ResNet here uses the same names (conv1, bn1, layer1..layer4,
downsample.0 / downsample.1), so an ImageNet state-dict file saved from torchvision loads with exact
key matching (its classifier `fc.*` is dropped, `num_batches_tracked` is ignored). BatchNorm is
frozen (`FrozenBatchNorm2d`: fixed statistics and affine terms, DETR) and the stem and layer1 do not
train. The output is the last stage (stride 32) projected to d by a 1x1 convolution; `stages=3` stops
after layer3 (stride 16, no layer4 parameters: ResNet-18 keeps 2.8 M of its 11.2 M), a twice finer
feature map, as DETR's dilated-C5 variant, at a quarter of the parameters. `forward_with_stride8`
also returns layer2's stride-8 map, which the optional per-object RoI features sample
(`motpose_core.model.roi`).

Frozen BatchNorm only makes sense with ImageNet weights: frozen at its initial values it is the
identity, so a backbone trained from scratch would have no normalisation at all. For training from
scratch `norm="group"` uses trainable GroupNorm (32 groups, Wu & He 2018; He et al. 2019 train
detectors from scratch with it) with the last norm of every trainable residual block initialised to
zero (torchvision's `zero_init_residual`). `freeze_stem=False` also trains the stem and layer1
(about 40 % more backbone time per training step on CPU; frozen, they stay random filters).

`pretrained` names a state-dict file of either kind: torchvision's ImageNet weights (BatchNorm
statistics: `norm="frozen_bn"`) or a GroupNorm trunk written by `motpose pretrain` (the same names,
norm affine terms only: `norm="group"`); a file of the other kind is refused with that advice.

Weights and activations are in channels-last memory (NHWC strides, the same NCHW shapes), the
layout oneDNN's CPU kernels and cuDNN's tensor-core kernels are fastest on.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from motpose_core.torchfile import read_torch_file

# name -> (block type, blocks per stage)
ARCHITECTURES = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
}
FROZEN_PREFIXES = ("conv1.", "bn1.", "layer1.")
CLASSIFIER_KEYS = ("fc.weight", "fc.bias")
GN_GROUPS = 32


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d whose statistics and affine parameters are fixed buffers (DETR)."""

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()  # (C,)
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


def make_norm(kind: str, channels: int) -> nn.Module:
    """The backbone's normalisation layer: FrozenBatchNorm2d ("frozen_bn") or GroupNorm ("group")."""
    if kind == "frozen_bn":
        return FrozenBatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(GN_GROUPS, channels)
    raise ValueError(f"unknown backbone norm {kind!r}; choose frozen_bn or group")


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None,
                 norm: str = "frozen_bn") -> None:
        super().__init__()
        self.conv1 = _conv3x3(cin, width, stride)
        self.bn1 = make_norm(norm, width)
        self.conv2 = _conv3x3(width, width)
        self.bn2 = make_norm(norm, width)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """torchvision's ResNet v1.5 bottleneck (stride on the 3x3 convolution)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None,
                 norm: str = "frozen_bn") -> None:
        super().__init__()
        self.conv1 = _conv1x1(cin, width)
        self.bn1 = make_norm(norm, width)
        self.conv2 = _conv3x3(width, width, stride)
        self.bn2 = make_norm(norm, width)
        self.conv3 = _conv1x1(width, width * self.expansion)
        self.bn3 = make_norm(norm, width * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """torchvision-named ResNet trunk without the classifier: image (B, 3, H, W) -> (B, C, H/s, W/s),
    s = 32 with all 4 stages, 16 with `stages=3`."""

    def __init__(self, name: str, norm: str = "frozen_bn", stages: int = 4) -> None:
        super().__init__()
        if name not in ARCHITECTURES:
            raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(ARCHITECTURES)}")
        kind, blocks = ARCHITECTURES[name]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.norm = norm
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = make_norm(norm, 64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.inplanes = 64
        self.layer1 = self._make_layer(block, 64, blocks[0], 1)
        self.layer2 = self._make_layer(block, 128, blocks[1], 2)
        self.layer3 = self._make_layer(block, 256, blocks[2], 2)
        if stages not in (3, 4):
            raise ValueError(f"backbone stages must be 3 or 4, got {stages!r}")
        self.layer4 = self._make_layer(block, 512, blocks[3], 2) if stages == 4 else nn.Identity()
        self.stages = stages
        self.num_channels = (512 if stages == 4 else 256) * block.expansion
        self.stride8_channels = 128 * block.expansion
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def _make_layer(self, block: type[nn.Module], width: int, count: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != width * block.expansion:
            downsample = nn.Sequential(_conv1x1(self.inplanes, width * block.expansion, stride),
                                       make_norm(self.norm, width * block.expansion))
        layers = [block(self.inplanes, width, stride, downsample, self.norm)]
        self.inplanes = width * block.expansion
        layers += [block(self.inplanes, width, norm=self.norm) for _ in range(1, count)]
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_with_stride8(x)[0]

    def forward_with_stride8(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) -> the last stage's map and layer2's (B, C2, H/8, W/8) (C2 = 128 * expansion)."""
        # Channels-last memory through the whole trunk: oneDNN's convolutions, norms and pooling run
        # faster on it than on NCHW on the CPU (measured in README "Speed"), in fp32 and bf16 alike.
        x = x.contiguous(memory_format=torch.channels_last)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # (B, 64, H/4, W/4)
        fine = self.layer2(self.layer1(x))  # (B, C2, H/8, W/8)
        return self.layer4(self.layer3(fine)), fine


def load_torchvision_weights(resnet: ResNet, path: str | Path) -> None:
    """Load a torchvision ImageNet state dict file into `resnet` (exact key match besides fc.*, and
    layer4.* for a 3-stage trunk)."""
    path = Path(path)
    state = read_torch_file(path, "pretrained backbone weights file (config field 'pretrained')",
                            missing=FileNotFoundError)
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a torchvision ResNet state dict, got {type(state).__name__}")
    state = {k: v for k, v in state.items() if k not in CLASSIFIER_KEYS
             and not (resnet.stages == 3 and k.startswith("layer4."))}
    has_statistics = "bn1.running_mean" in state
    if has_statistics != (resnet.norm == "frozen_bn"):
        kind = "ImageNet BatchNorm weights" if has_statistics else "a GroupNorm trunk (motpose pretrain)"
        need = "frozen_bn" if has_statistics else "group"
        raise ValueError(f"{path}: holds {kind}: set the config's backbone_norm to {need!r} "
                         f"(it is {resnet.norm!r})")
    try:
        resnet.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{path}: does not match the configured ResNet ({exc})") from exc


def zero_init_residuals(resnet: ResNet, skip_layer1: bool) -> None:
    """Start every trainable residual block as the identity (its last norm's scale = 0); a frozen
    block (`skip_layer1`) keeps its random branch, which would otherwise stay zero for good."""
    layers = [resnet.layer2, resnet.layer3] + ([resnet.layer4] if resnet.stages == 4 else [])
    if not skip_layer1:
        layers.insert(0, resnet.layer1)
    for layer in layers:
        for block in layer:
            nn.init.zeros_(block.bn2.weight if isinstance(block, BasicBlock) else block.bn3.weight)


class Backbone(nn.Module):
    """ResNet trunk + 1x1 projection to d: (B, 3, H, W) normalised image -> (B, d, H/s, W/s)."""

    def __init__(self, name: str, d_model: int, pretrained: str | Path | None = None,
                 norm: str = "frozen_bn", freeze_stem: bool = True, stages: int = 4) -> None:
        super().__init__()
        self.body = ResNet(name, norm, stages)
        if pretrained is not None:
            load_torchvision_weights(self.body, pretrained)
        elif norm == "group":
            zero_init_residuals(self.body, skip_layer1=freeze_stem)
        if freeze_stem:
            for pname, param in self.body.named_parameters():
                if pname.startswith(FROZEN_PREFIXES):
                    param.requires_grad_(False)
        self.input_proj = nn.Conv2d(self.body.num_channels, d_model, kernel_size=1)
        self.to(memory_format=torch.channels_last)  # the convolution weights, as the activations

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.input_proj(self.body(images))

    def forward_with_stride8(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) -> the projected map (B, d, H/s, W/s) and layer2's (B, C2, H/8, W/8)."""
        projected, fine, _ = self.forward_maps(images)
        return projected, fine

    def forward_maps(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) -> the projected map (B, d, H/s, W/s), layer2's (B, C2, H/8, W/8) and the last
        stage's before the projection (B, C, H/s, W/s)."""
        last, fine = self.body.forward_with_stride8(images)
        return self.input_proj(last), fine, last
