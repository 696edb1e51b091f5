"""The RoI pose head: each object's box refined and its rotation read off the RoI map inside it (a
convergence aid).

Not in the paper. In the detector the rotation MLP reads the keypoints and the object embedding, and
its rotation stayed a constant guess in every A/B. A reader of the stride-8 patch inside an object's
box, fitted on its own, read unseen objects' rotations to 20-30 deg modulo half turns at the true
boxes, failed at boxes as far off as the detector's (IoU 0.6), and recovered much of it at boxes
refined from the same patch (IoU 0.8) (docs/EXPERIMENTS.md, 2026-12-24: tools/research/trunk_probe.py).
`RoIHead` is that two-stage read inside the detector, as a two-stage detector's RoI heads: a box
reader turns the patch inside a box into R-CNN deltas (centre offsets in box units, log side
scales), and a rotation reader, at the refined box (no gradient through it), turns the patch there
into a 6-D rotation and 4 half-turn logits (which of the rotation's half turns about the model axes,
`HALF_TURNS`, is the object's; the rotation loss forgives them). Each reader: a 1 x 1 reduction of
the map, the S x S grid of `motpose_core.model.roi` inside the box, three 3 x 3 convolutions (the
last of stride 2) and an MLP. Their last layers start at zero: the given box, the identity rotation.

With `translation` (`model.roi_translation`) a third reader, at the refined box, reads the object's
translation as CDPN / GDR-Net's scale-invariant translation (SITE): the projected centre as an offset
in units of the box's sides, the depth as the log of its ratio to the depth at which an object
`NOMINAL_SIZE_M` across would fill the box's longer side (`site_translation`). Each term is free of the
object's distance and of the camera, which the detector's translation (from the keypoints' centroid
and a depth regressed from their 64 values) is not.

The model trains it on the true boxes of the supervised frame displaced as a detector's would be
(`reader_box_noise`), by its own losses (criterion roi_bbox, roi_giou, roi_rot, roi_half_turn,
roi_trans); at inference it reads inside each query's predicted box, and its box, rotation and half
turn (and translation) are the query's.
"""

from __future__ import annotations

import torch
from torch import nn

from motpose_core.geometry import HALF_TURNS
from motpose_core.model import geometry
from motpose_core.model.heads import MLP
from motpose_core.model.roi import GRID, REDUCED_CHANNELS, sample_patches

CONV_CHANNELS = 64  # the first two convolutions' width; the last doubles it
HIDDEN = 256  # the MLPs' width
MAX_LOG_SCALE = 2.0  # a refined side is at most e^2 times the given one (or 1 / e^2)
# the packed output per box: refined box (4), 6-D rotation (6), half-turn logits (4); with the
# translation reader 3 more: the SITE read (centre offset in box units (2), log depth ratio (1))
PACKED = 4 + 6 + len(HALF_TURNS)
SITE = 3
NOMINAL_SIZE_M = 0.1  # a zero depth read: an object this large (metres) fills the box's longer side
MAX_LOG_DEPTH = 3.0  # the depth is at most e^3 times that (or 1 / e^3)


def conv_reader(channels: int) -> nn.Sequential:
    """(M, channels, S, S) -> (M, 2 CONV_CHANNELS ceil(S / 2)^2): 3 x 3 convolutions, the last of stride 2."""
    return nn.Sequential(nn.Conv2d(channels, CONV_CHANNELS, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(CONV_CHANNELS, CONV_CHANNELS, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(CONV_CHANNELS, 2 * CONV_CHANNELS, 3, stride=2, padding=1), nn.ReLU(),
                         nn.Flatten(1))


class PatchReader(nn.Module):
    """RoI map (M, C, h8, w8) + boxes (M, G, 4) cxcywh normalised -> (M, G, out) read off each patch."""

    def __init__(self, in_channels: int, out: int) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(in_channels, REDUCED_CHANNELS, kernel_size=1)
        self.conv = conv_reader(REDUCED_CHANNELS)
        self.mlp = MLP(2 * CONV_CHANNELS * ((GRID + 1) // 2) ** 2, HIDDEN, out, 3)
        self.mlp.zero_last()

    def forward(self, fine: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        patches = sample_patches(self.reduce(fine), boxes[None])[0]  # (M, G, R, S, S)
        return self.mlp(self.conv(patches.flatten(0, 1))).unflatten(0, patches.shape[:2])


def refine_boxes(boxes: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """Boxes (..., 4) cxcywh and deltas (..., 4) -> the centres moved by deltas[:2] x the sides, the
    sides scaled by exp(deltas[2:]) (clamped to +-MAX_LOG_SCALE)."""
    scale = deltas[..., 2:].clamp(-MAX_LOG_SCALE, MAX_LOG_SCALE).exp()
    return torch.cat([boxes[..., :2] + boxes[..., 2:] * deltas[..., :2], boxes[..., 2:] * scale], dim=-1)


def site_translation(boxes: torch.Tensor, site: torch.Tensor, K: torch.Tensor,
                     image_size: tuple[int, int]) -> torch.Tensor:
    """Boxes (..., 4) cxcywh normalised (those the translation reader read at), its SITE read (..., 3)
    and K (..., 3, 3) at image_size (W, H) -> camera translations (..., 3), metres: the projected
    centre at the box centre + site[:2] x the box's sides, the depth exp(site[2]) (clamped to
    +-MAX_LOG_DEPTH) times f NOMINAL_SIZE_M / (the box's longer side in pixels)."""
    scale = boxes.new_tensor(image_size)  # (2,) W, H
    uv = (boxes[..., :2] + boxes[..., 2:] * site[..., :2]) * scale - 0.5  # (..., 2) pixels
    side = (boxes[..., 2:] * scale).amax(dim=-1).clamp(min=1.0)  # (...) pixels
    ratio = site[..., 2].clamp(-MAX_LOG_DEPTH, MAX_LOG_DEPTH).exp()
    z = geometry.mean_focal(K) * NOMINAL_SIZE_M / side * ratio
    return geometry.backproject(uv, z, K)


def site_targets(boxes: torch.Tensor, t: torch.Tensor, K: torch.Tensor,
                 image_size: tuple[int, int]) -> torch.Tensor:
    """The SITE read (..., 3) that `site_translation` turns into the translations t (..., 3) at the
    boxes (..., 4) with K (..., 3, 3) (before its depth clamp)."""
    scale = boxes.new_tensor(image_size)
    centre = (geometry.project(t[..., None, :], K)[..., 0, :] + 0.5) / scale  # (..., 2) normalised
    offsets = (centre - boxes[..., :2]) / boxes[..., 2:].clamp(min=1e-6)
    side = (boxes[..., 2:] * scale).amax(dim=-1).clamp(min=1.0)
    log_ratio = torch.log(t[..., 2].clamp(min=1e-3) * side / (geometry.mean_focal(K) * NOMINAL_SIZE_M))
    return torch.cat([offsets, log_ratio[..., None]], dim=-1)


class RoIHead(nn.Module):
    """RoI map (M, C, h8, w8) + boxes (M, G, 4) -> packed (M, G, PACKED (+ SITE)) (`unpack`): the
    refined box, the 6-D rotation read at it and the half-turn logits (and the SITE read)."""

    def __init__(self, in_channels: int, translation: bool = False) -> None:
        super().__init__()
        self.box_reader = PatchReader(in_channels, 4)
        self.rotation_reader = PatchReader(in_channels, 6 + len(HALF_TURNS))
        self.translation_reader = PatchReader(in_channels, SITE) if translation else None
        self.register_buffer("rot6d_offset", torch.tensor(geometry.IDENTITY_6D), persistent=False)

    def forward(self, fine: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        boxes = boxes.detach().float()
        refined = refine_boxes(boxes, self.box_reader(fine, boxes).float())  # (M, G, 4)
        read = self.rotation_reader(fine, refined.detach()).float()  # (M, G, 10)
        parts = [refined, read[..., :6] + self.rot6d_offset, read[..., 6:]]
        if self.translation_reader is not None:
            parts.append(self.translation_reader(fine, refined.detach()).float())  # (M, G, 3)
        return torch.cat(parts, dim=-1)


def unpack(packed: torch.Tensor) -> dict[str, torch.Tensor]:
    """(..., PACKED (+ SITE)) -> "boxes" (..., 4), "rot6d" (..., 6), "R" (..., 3, 3), "half_turn"
    (..., 4) (and "site" (..., 3))."""
    rot6d = packed[..., 4:10]
    out = {"boxes": packed[..., :4], "rot6d": rot6d, "R": geometry.rot6d_to_matrix(rot6d),
           "half_turn": packed[..., 10:PACKED]}
    if packed.shape[-1] == PACKED + SITE:
        out["site"] = packed[..., PACKED:]
    return out
