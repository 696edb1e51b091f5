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

With `translation` (`model.roi_translation`) a third reader, at the refined box, reads where the
object's centre projects, as an offset in units of the box's sides (the centre part of CDPN / GDR-Net's
scale-invariant translation): the translation is that pixel's ray at the detector's depth
(`centre_translation`). With `depth` (`model.roi_depth`) a fourth reader, at the refined box, reads
the depth as the log of its ratio to the pose head's prior (`model.depth_prior` x f / f_train, as
`heads.decode_pose`), its MLP also given the logs of the box's sides (the patch is resampled to a fixed
grid, so it sees no scale otherwise); that depth replaces the pose head's on the centre's ray. Read
relative to the box's size alone, as CDPN does, the depth was 3-4 times worse than the pose head's
(8-10 cm against 2-3), since a box here bounds the visible part only; the pose head's is itself no
better than a constant at the bin's distance, while a reader of the patch and the box size, trained by
the L1 of the log depth, read it 2-4 times better (docs/EXPERIMENTS.md, 2026-12-24 (3)).

With `classes` (`model.roi_class`, the number of object classes) a last reader, at the refined box,
reads the object's class, as a two-stage detector's RoI head classifies its proposals: at inference the
query keeps the detector's no-object probability and the reader's distribution shares out the rest.

The model trains it on the true boxes of the supervised frame displaced as a detector's would be
(`reader_box_noise`), by its own losses (criterion roi_bbox, roi_giou, roi_rot, roi_half_turn,
roi_trans, roi_depth, roi_cls); at inference it reads inside each query's predicted box, and its box,
rotation and half turn (and translation, and class) are the query's.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from motpose_core.geometry import HALF_TURNS
from motpose_core.model import geometry
from motpose_core.model.heads import MLP
from motpose_core.model.roi import GRID, REDUCED_CHANNELS, sample_patches

if TYPE_CHECKING:
    from motpose_core.model.config import ModelConfig

CONV_CHANNELS = 64  # the first two convolutions' width; the last doubles it
HIDDEN = 256  # the MLPs' width
MIN_SIDE = 1e-4  # a box side (normalised) the size read clamps to
MAX_LOG_SCALE = 2.0  # a refined side is at most e^2 times the given one (or 1 / e^2)
# the packed output per box: refined box (4), 6-D rotation (6), half-turn logits (4); with the
# translation reader 2 more: the projected centre's offset from the box centre in units of its sides;
# with the depth reader 1 more: the log of the depth's ratio to the prior (`read_depth`); with the class
# reader the class logits last
PACKED = 4 + 6 + len(HALF_TURNS)
CENTRE = 2
DEPTH = 1


def conv_reader(channels: int) -> nn.Sequential:
    """(M, channels, S, S) -> (M, 2 CONV_CHANNELS ceil(S / 2)^2): 3 x 3 convolutions, the last of stride 2."""
    return nn.Sequential(nn.Conv2d(channels, CONV_CHANNELS, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(CONV_CHANNELS, CONV_CHANNELS, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(CONV_CHANNELS, 2 * CONV_CHANNELS, 3, stride=2, padding=1), nn.ReLU(),
                         nn.Flatten(1))


class PatchReader(nn.Module):
    """RoI map (M, C, h8, w8) + boxes (M, G, 4) cxcywh normalised -> (M, G, out) read off each patch;
    with `box_size` the MLP also reads log(w), log(h) of each box."""

    def __init__(self, in_channels: int, out: int, box_size: bool = False) -> None:
        super().__init__()
        self.box_size = box_size
        self.reduce = nn.Conv2d(in_channels, REDUCED_CHANNELS, kernel_size=1)
        self.conv = conv_reader(REDUCED_CHANNELS)
        self.mlp = MLP(2 * CONV_CHANNELS * ((GRID + 1) // 2) ** 2 + (2 if box_size else 0), HIDDEN, out, 3)
        self.mlp.zero_last()

    def forward(self, fine: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        patches = sample_patches(self.reduce(fine), boxes[None])[0]  # (M, G, R, S, S)
        features = self.conv(patches.flatten(0, 1))  # (M G, F)
        if self.box_size:
            sides = boxes.flatten(0, 1)[:, 2:].float().clamp(min=MIN_SIDE).log()  # (M G, 2)
            features = torch.cat([features, sides.to(features.dtype)], dim=-1)
        return self.mlp(features).unflatten(0, patches.shape[:2])


def refine_boxes(boxes: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """Boxes (..., 4) cxcywh and deltas (..., 4) -> the centres moved by deltas[:2] x the sides, the
    sides scaled by exp(deltas[2:]) (clamped to +-MAX_LOG_SCALE)."""
    scale = deltas[..., 2:].clamp(-MAX_LOG_SCALE, MAX_LOG_SCALE).exp()
    return torch.cat([boxes[..., :2] + boxes[..., 2:] * deltas[..., :2], boxes[..., 2:] * scale], dim=-1)


def centre_pixels(boxes: torch.Tensor, centre: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """Boxes (..., 4) cxcywh normalised (those the translation reader read at) and its read (..., 2)
    -> the projected centre (..., 2) in pixels of image_size (W, H): the box centre + the read x
    the box's sides (normalised = (pixel + 0.5) / size, as `heads.decode_pose`)."""
    return (boxes[..., :2] + boxes[..., 2:] * centre) * boxes.new_tensor(image_size) - 0.5


def centre_translation(boxes: torch.Tensor, centre: torch.Tensor, z: torch.Tensor, K: torch.Tensor,
                       image_size: tuple[int, int]) -> torch.Tensor:
    """The translation (..., 3), metres, whose projection is `centre_pixels` of the read, at depth z
    (...) with K (..., 3, 3)."""
    return geometry.backproject(centre_pixels(boxes, centre, image_size), z, K)


def centre_targets(boxes: torch.Tensor, t: torch.Tensor, K: torch.Tensor,
                   image_size: tuple[int, int]) -> torch.Tensor:
    """The read (..., 2) at the boxes (..., 4) whose `centre_pixels` is the projection of the
    translations t (..., 3) with K (..., 3, 3)."""
    centre = (geometry.project(t[..., None, :], K)[..., 0, :] + 0.5) / boxes.new_tensor(image_size)
    return (centre - boxes[..., :2]) / boxes[..., 2:].clamp(min=1e-6)


def read_depth(log_depth: torch.Tensor, K: torch.Tensor, depth_prior: float, f_train: float) -> torch.Tensor:
    """The depth reader's read (...) -> depth (...) in metres for cameras K (..., 3, 3) at the model input
    size: depth_prior x f / f_train x exp(read), the pose head's prior at a zero read."""
    return depth_prior * geometry.mean_focal(K) / f_train * log_depth.exp()


class RoIHead(nn.Module):
    """RoI map (M, C, h8, w8) + boxes (M, G, 4) -> packed (M, G, PACKED (+ CENTRE (+ DEPTH)) (+ classes))
    (`unpack`): the refined box, the 6-D rotation read at it and the half-turn logits (and the centre
    read, and the depth read; and the class logits)."""

    def __init__(self, in_channels: int, translation: bool = False, depth: bool = False,
                 classes: int = 0) -> None:
        super().__init__()
        if depth and not translation:
            raise ValueError("RoIHead: the depth reader needs the translation reader (the centre's ray)")
        self.classes = classes
        self.box_reader = PatchReader(in_channels, 4)
        self.rotation_reader = PatchReader(in_channels, 6 + len(HALF_TURNS))
        # built before the translation readers: a fresh head's other weights whichever of those it has
        self.class_reader = PatchReader(in_channels, classes) if classes else None
        self.translation_reader = PatchReader(in_channels, CENTRE) if translation else None
        self.depth_reader = PatchReader(in_channels, DEPTH, box_size=True) if depth else None
        self.register_buffer("rot6d_offset", torch.tensor(geometry.IDENTITY_6D), persistent=False)

    @classmethod
    def from_config(cls, in_channels: int, cfg: ModelConfig) -> RoIHead:
        """The head a model config asks for (`roi_translation`, `roi_depth`, `roi_class`)."""
        return cls(in_channels, cfg.roi_translation, cfg.roi_depth, cfg.num_classes if cfg.roi_class else 0)

    def forward(self, fine: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        boxes = boxes.detach().float()
        refined = refine_boxes(boxes, self.box_reader(fine, boxes).float())  # (M, G, 4)
        read = self.rotation_reader(fine, refined.detach()).float()  # (M, G, 10)
        parts = [refined, read[..., :6] + self.rot6d_offset, read[..., 6:]]
        for reader in (self.translation_reader, self.depth_reader, self.class_reader):
            if reader is not None:  # (M, G, 2), (M, G, 1), (M, G, classes)
                parts.append(reader(fine, refined.detach()).float())
        return torch.cat(parts, dim=-1)


def unpack(packed: torch.Tensor, classes: int = 0) -> dict[str, torch.Tensor]:
    """(..., PACKED (+ CENTRE (+ DEPTH)) (+ classes)) -> "boxes" (..., 4), "rot6d" (..., 6), "R"
    (..., 3, 3), "half_turn" (..., 4) (and "centre" (..., 2), and "log_depth" (...), `read_depth`'s
    input; with `classes` (`RoIHead.classes`), "class_logits" (..., classes))."""
    rot6d = packed[..., 4:10]
    out = {"boxes": packed[..., :4], "rot6d": rot6d, "R": geometry.rot6d_to_matrix(rot6d),
           "half_turn": packed[..., 10:PACKED]}
    width = packed.shape[-1] - classes
    if width >= PACKED + CENTRE:
        out["centre"] = packed[..., PACKED:PACKED + CENTRE]
    if width == PACKED + CENTRE + DEPTH:
        out["log_depth"] = packed[..., PACKED + CENTRE]
    if classes:
        out["class_logits"] = packed[..., width:]
    return out


def class_logits(logits: torch.Tensor, read: torch.Tensor) -> torch.Tensor:
    """The detector's logits (..., C+1) (the last: no object) and the class reader's (..., C) -> logits
    (..., C+1) whose softmax keeps the detector's no-object probability and shares the rest out as the
    reader's softmax."""
    log_p = logits.float().log_softmax(-1)
    log_object = torch.log1p(-log_p[..., -1:].exp().clamp(max=1.0 - 1e-6))  # (..., 1): log(1 - p_no)
    return torch.cat([log_object + read.float().log_softmax(-1), log_p[..., -1:]], dim=-1)
