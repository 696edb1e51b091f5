"""The MOTPose training loss: Hungarian matching, then the paper's five weighted loss components.

Terms (paper weights in `LossWeights`): class NLL with the no-object class weighted 0.1 (1); box L1 (5)
and generalised IoU (2); IBB keypoint L1 (10) and cross-ratio consistency (1); pose (0.05) =
translation L2 + rotation PLoss (non-symmetric) or ShapeMatch-loss SLoss (symmetric objects, PoseCNN);
temporal consistency (0.1) = L2 between object embeddings of consecutive frames (slot by slot; with query
selection between nearest reference boxes). Every decoder layer in
`aux_outputs` gets the same per-frame losses with its own matching (DETR auxiliary losses).

Not in the paper, off by default (weight 0): `enc_cls`, a dense class loss on the encoder output
(`enc_logits`, the model's `encoder_class_head`), a convergence aid in the spirit of two-stage
Deformable DETR's class loss on encoder proposals: every encoder cell is trained, with the no-object
weight `eos_coef`, to the class of the smallest ground-truth box containing the cell's centre. With
query selection, `enc_bbox` / `enc_giou` train the box every such cell proposes (`enc_boxes`) to that
ground-truth box (L1 and 1 - GIoU, averaged over the covered cells).

Not in the paper either, off by default: `dense_cls` and `dense_coords`, the losses of the model's dense
head (`dense_stride` or `roi_map: dense`; targets from `data.dense_targets`): per-cell class NLL over
every cell (background included, unweighted) and the L1 of the normalised object coordinates, averaged
over the cells and axes with a valid coordinate. Symmetric objects get no coordinate loss (their object
frame is ambiguous up to the symmetry, which the catalogue does not describe); their cells still train
the class.

Not in the paper, off by default: `reader_kp`, the keypoint L1 of the teacher-forced keypoint reader
(`model.keypoint_reader_teacher`): its keypoints at the true boxes of the supervised frame
(`teacher_keypoints`, no matching needed) against those objects' keypoints.

Not in the paper, off by default: `rotation_half_turns` takes the PLoss of non-symmetric objects to
the nearest of the true rotation's half turns about the model axes (`half_turn_ploss`), and
`half_turn` trains the model's half-turn logits (`pred_half_turn`, `model.half_turn_class`) by
cross-entropy to the half turn that takes the regressed rotation nearest the truth (the identity for
symmetric objects, whose rotation the ShapeMatch-loss trains in full).

Normalisation (DETR): sums over matched objects are divided by the number of ground-truth objects,
averaged over the data-parallel group. Our choices where the paper is silent: keypoint L1 is summed over
(x, y) and averaged over the 32 points of an object; translation L2 is the squared distance in metres;
the cross-ratio term is the mean over an object's usable edges (predicted edge length >= `cr_min_edge`).
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import asdict, dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from motpose_core.geometry import HALF_TURNS, ibb_edges
from motpose_core.model.geometry import CROSS_RATIO_SQ, cell_centres, cross_ratio_sq
from motpose_core.model.matcher import HungarianMatcher, box_cxcywh_to_xyxy, generalized_box_iou
from motpose_core.model.roi_head import centre_targets

LOGGED_METRICS = ("class_error",)  # returned with the loss terms, not part of the total


ROI_ROTATION_LOSSES = ("ploss", "frobenius")  # the RoI head's rotation loss (SetCriterion.roi_rotation)
MIN_DEPTH = 1e-3  # metres: a true depth the log-depth loss clamps to (an object at the lens)


def base_term(key: str, terms: Collection[str]) -> str:
    """The weighted term a loss key belongs to: the key itself, or the term that an auxiliary
    decoder layer's copy (`loss_kp_0`, `loss_kp_1`, ...) repeats."""
    return key if key in terms else key.rsplit("_", 1)[0]


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms; the defaults are the paper's (Implementation Details)."""

    cls: float = 1.0
    bbox: float = 5.0
    giou: float = 2.0
    keypoints: float = 10.0
    cross_ratio: float = 1.0
    pose: float = 0.05
    temporal: float = 0.1
    enc_cls: float = 0.0  # not in the paper: dense encoder class loss (module docstring)
    enc_bbox: float = 0.0  # not in the paper: dense encoder box L1 (query selection's proposals)
    enc_giou: float = 0.0  # not in the paper: dense encoder box GIoU
    dense_cls: float = 0.0  # not in the paper: per-pixel class NLL of the dense head
    dense_coords: float = 0.0  # not in the paper: per-pixel object-coordinate L1 of the dense head
    reader_kp: float = 0.0  # not in the paper: keypoint L1 of the teacher-forced keypoint reader
    half_turn: float = 0.0  # not in the paper: cross-entropy of the half-turn logits
    roi_bbox: float = 0.0  # not in the paper: the RoI head's refined box L1 (at true boxes)
    roi_giou: float = 0.0  # not in the paper: the RoI head's refined box 1 - GIoU
    roi_rot: float = 0.0  # not in the paper: the RoI head's rotation PLoss to the nearest half turn / SLoss
    roi_half_turn: float = 0.0  # not in the paper: cross-entropy of the RoI head's half-turn logits
    roi_trans: float = 0.0  # not in the paper: L1 of the RoI head's centre read (roi_translation)
    roi_depth: float = 0.0  # not in the paper: L1 of the log of the RoI head's depth read (roi_depth)
    roi_cls: float = 0.0  # not in the paper: cross-entropy of the RoI head's class read (roi_class)

    def per_term(self) -> dict[str, float]:
        """Weight of each loss key the criterion returns (both pose parts share the pose weight)."""
        return {"loss_ce": self.cls, "loss_bbox": self.bbox, "loss_giou": self.giou,
                "loss_kp": self.keypoints, "loss_cr": self.cross_ratio, "loss_t": self.pose,
                "loss_rot": self.pose, "loss_temporal": self.temporal, "loss_enc_cls": self.enc_cls,
                "loss_enc_bbox": self.enc_bbox, "loss_enc_giou": self.enc_giou,
                "loss_dense_cls": self.dense_cls, "loss_dense_coords": self.dense_coords,
                "loss_reader_kp": self.reader_kp, "loss_half_turn": self.half_turn,
                "loss_roi_bbox": self.roi_bbox, "loss_roi_giou": self.roi_giou, "loss_roi_rot": self.roi_rot,
                "loss_roi_half_turn": self.roi_half_turn, "loss_roi_trans": self.roi_trans,
                "loss_roi_depth": self.roi_depth, "loss_roi_cls": self.roi_cls}

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@torch.no_grad()
def class_error(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """DETR's class_error: 100 - top-1 accuracy (%) of the matched queries, logits (K, C+1), labels
    (K,); 0 when nothing is matched. A logged metric, not a loss."""
    if labels.numel() == 0:
        return logits.new_zeros(())
    return 100.0 - 100.0 * (logits.argmax(-1) == labels).float().mean()


def cell_assignment(boxes: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(h, w) index of the smallest box (n, 4) cxcywh normalised that contains each cell's centre on
    an h x w grid over the image, -1 where none does."""
    out = torch.full((h, w), -1, dtype=torch.int64, device=boxes.device)
    if boxes.numel() == 0:
        return out
    ys, xs = cell_centres(h, w, boxes.device, boxes.dtype)
    x1, y1, x2, y2 = box_cxcywh_to_xyxy(boxes)[:, :, None, None].unbind(1)  # (n, 1, 1) each
    inside = ((xs[None, None] >= x1) & (xs[None, None] <= x2)
              & (ys[None, :, None] >= y1) & (ys[None, :, None] <= y2))  # (n, h, w)
    area = (boxes[:, 2] * boxes[:, 3])[:, None, None]  # (n, 1, 1)
    smallest = torch.where(inside, area, float("inf")).argmin(0)  # (h, w)
    return torch.where(inside.any(0), smallest, out)


def cell_labels(boxes: torch.Tensor, labels: torch.Tensor, h: int, w: int, no_object: int) -> torch.Tensor:
    """(h, w) class index per cell: the label of its `cell_assignment` box, `no_object` where none."""
    return assigned_labels(cell_assignment(boxes, h, w), labels, no_object)


def assigned_labels(index: torch.Tensor, labels: torch.Tensor, no_object: int) -> torch.Tensor:
    """The labels (n,) of a `cell_assignment` grid (h, w), `no_object` where it is -1."""
    padded = torch.cat([labels.to(index.device), labels.new_full((1,), no_object).to(index.device)])
    return padded[index]  # index -1 picks the appended no-object label


def cross_ratio_loss(keypoints: torch.Tensor, min_edge: float = 0.1) -> torch.Tensor:
    """(M, 32, 2) IBB keypoints -> (M,) mean smooth-L1(CR^2 / (4/3)^2, 1) over the usable edges.

    An edge whose end points lie closer than `min_edge` (normalised image units) is foreshortened and
    skipped; an object without usable edges contributes 0.
    """
    keypoints = keypoints.float()
    edges = torch.as_tensor(ibb_edges(), device=keypoints.device)  # (12, 4)
    length = (keypoints[:, edges[:, 0]] - keypoints[:, edges[:, 3]]).norm(dim=-1)  # (M, 12)
    usable = (length >= min_edge).float()
    ratio = cross_ratio_sq(keypoints) / CROSS_RATIO_SQ  # (M, 12)
    per_edge = F.smooth_l1_loss(ratio, torch.ones_like(ratio), reduction="none")
    return (per_edge * usable).sum(-1) / usable.sum(-1).clamp(min=1.0)


def keypoint_l1(keypoints: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(K, 32, 2) keypoints and targets -> (K,) L1 summed over (x, y), averaged over the points."""
    return (keypoints - target).abs().sum(-1).mean(-1)


def ploss(R_pred: torch.Tensor, R_gt: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """PoseCNN PLoss: R (M, 3, 3), points (M, P, 3) -> (M,) 1/(2P) sum_x ||R_pred x - R_gt x||^2."""
    diff = points @ (R_pred - R_gt).transpose(-1, -2)  # (M, P, 3)
    return 0.5 * diff.pow(2).sum(-1).mean(-1)


def half_turn_ploss(R_pred: torch.Tensor, R_gt: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(M,) PLoss to the nearest of R_gt's half turns about the model axes (`HALF_TURNS`, a box's
    rotational symmetries): a rotation the looks leave a half turn off is not pulled to the mean of
    the turns, which every ambiguous look's PLoss regression predicts (docs/EXPERIMENTS.md)."""
    turns = torch.as_tensor(HALF_TURNS, dtype=R_gt.dtype, device=R_gt.device)  # (4, 3, 3)
    turned = R_gt[:, None] @ turns  # (M, 4, 3, 3)
    losses = ploss(R_pred[:, None].expand_as(turned).flatten(0, 1), turned.flatten(0, 1),
                   points.repeat_interleave(len(turns), dim=0))  # (M*4,)
    return losses.unflatten(0, (len(R_pred), len(turns))).min(dim=1).values


def half_turn_distances(R: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """(M, 4) squared Frobenius distances of R H to R_gt for R, R_gt (M, 3, 3) and each H of `HALF_TURNS`
    (the same as of R to R_gt H: a half turn is its own inverse)."""
    turns = torch.as_tensor(HALF_TURNS, dtype=R.dtype, device=R.device)  # (4, 3, 3)
    return ((R[:, None] @ turns - R_gt[:, None]) ** 2).sum((-1, -2))


def nearest_half_turn(R: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """(M,) index into `HALF_TURNS` of the half turn H that takes R (M, 3, 3) nearest R_gt (M, 3, 3)."""
    return half_turn_distances(R, R_gt).argmin(dim=1)


def half_turn_frobenius(R: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """(M,) squared Frobenius distance of R (M, 3, 3) to the nearest half turn of R_gt: free of the
    object's size, which scales PLoss (the RoI head's `roi_rotation: frobenius`)."""
    return half_turn_distances(R, R_gt).min(dim=1).values


def sloss(R_pred: torch.Tensor, R_gt: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """PoseCNN ShapeMatch-loss: (M,) 1/(2P) sum_x1 min_x2 ||R_pred x1 - R_gt x2||^2 (symmetric objects)."""
    est = points @ R_pred.transpose(-1, -2)  # (M, P, 3)
    gt = points @ R_gt.transpose(-1, -2)  # (M, P, 3)
    nearest = torch.cdist(est, gt).min(dim=-1).values  # (M, P)
    return 0.5 * nearest.pow(2).mean(-1)


def num_targets_global(targets: list[dict[str, torch.Tensor]], device: torch.device) -> float:
    """Number of GT objects in the batch, averaged over the data-parallel group; at least 1 (DETR)."""
    count = torch.tensor([float(sum(len(t["labels"]) for t in targets))], device=device)
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(count)
        count = count / dist.get_world_size()
    return max(float(count.item()), 1.0)


def dense_losses(logits: torch.Tensor, coords: torch.Tensor, labels: torch.Tensor,
                 coord_targets: torch.Tensor, coord_mask: torch.Tensor,
                 symmetric: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-cell class NLL and coordinate L1 over any leading shape (...): logits (..., C+1), coords and
    coord_targets (..., 3), labels (...) class indices (C = background), coord_mask (...) bool where the
    targets hold coordinates, symmetric (C,) bool per class. The L1 is the mean over the 3 axes of the
    masked cells of non-symmetric objects (a symmetric object's coordinates are ambiguous)."""
    per_class = torch.cat([symmetric, symmetric.new_zeros(1)])  # (C+1,) background: not symmetric
    valid = coord_mask & ~per_class[labels]  # (...)
    error = (coords.float() - coord_targets.float()).abs().sum(-1) * valid  # (...)
    return {"loss_dense_cls": F.cross_entropy(logits.float().flatten(0, -2), labels.flatten()),
            "loss_dense_coords": error.sum() / (3.0 * valid.sum()).clamp(min=1.0)}


class SetCriterion(nn.Module):
    """Computes the weighted Hungarian loss of a MOTPose output dict against per-image targets."""

    def __init__(self, num_classes: int, matcher: HungarianMatcher, model_points: torch.Tensor,
                 symmetric: torch.Tensor, weights: LossWeights | None = None, eos_coef: float = 0.1,
                 cr_min_edge: float = 0.1, rotation_half_turns: bool = False,
                 roi_rotation: str = "ploss", image_size: tuple[int, int] | None = None) -> None:
        """model_points (C, P, 3) metres per class index; symmetric (C,) bool per class index;
        `rotation_half_turns`: the PLoss of the non-symmetric objects is taken to the nearest of the
        true rotation's half turns (`half_turn_ploss`); `roi_rotation`: the RoI head's rotation loss,
        "ploss" (as the pose loss with half turns) or "frobenius" (`half_turn_frobenius`, every object);
        `image_size` (W, H), the size the targets' K refer to, is needed by the RoI head's translation
        loss (roi_translation) only."""
        super().__init__()
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        if roi_rotation not in ROI_ROTATION_LOSSES:
            raise ValueError(f"criterion: roi_rotation must be one of {', '.join(ROI_ROTATION_LOSSES)}, "
                             f"got {roi_rotation!r}")
        self.roi_rotation = roi_rotation
        if model_points.shape[0] != num_classes or symmetric.shape != (num_classes,):
            raise ValueError(f"criterion: need model points and symmetry flags for {num_classes} classes, "
                             f"got {tuple(model_points.shape)} and {tuple(symmetric.shape)}")
        self.num_classes = num_classes
        self.matcher = matcher
        self.weights = weights or LossWeights()
        self.cr_min_edge = cr_min_edge
        self.rotation_half_turns = rotation_half_turns
        empty_weight = torch.ones(num_classes + 1)
        empty_weight[-1] = eos_coef
        self.register_buffer("empty_weight", empty_weight)
        self.register_buffer("model_points", model_points.float())
        self.register_buffer("symmetric", symmetric.bool())

    @classmethod
    def from_catalog(cls, catalog, matcher: HungarianMatcher, weights: LossWeights | None = None,
                     num_points: int = 500, eos_coef: float = 0.1, cr_min_edge: float = 0.1,
                     rotation_half_turns: bool = False, roi_rotation: str = "ploss",
                     image_size: tuple[int, int] | None = None) -> SetCriterion:
        """Build with `num_points` model points per object from an ObjectCatalog (class = obj_id - 1)."""
        points = torch.stack([torch.as_tensor(catalog.model_points(i, num_points)) for i in catalog.ids])
        symmetric = torch.tensor([catalog[i].symmetric for i in catalog.ids], dtype=torch.bool)
        return cls(catalog.num_classes, matcher, points, symmetric, weights, eos_coef, cr_min_edge,
                   rotation_half_turns, roi_rotation, image_size)

    def forward(self, outputs: dict, targets: list[dict[str, torch.Tensor]],
                frame_targets: list[list[dict[str, torch.Tensor]]] | None = None,
                window_targets: list[list[dict[str, torch.Tensor]]] | None = None) -> dict[str, torch.Tensor]:
        """Loss terms (unweighted, aux layers suffixed `_0`, `_1`, ...) plus `loss`, the weighted total.

        `targets` holds one dict per image of the frame the outputs are for (labels, boxes, keypoints, R, t).
        With `outputs["frame_outputs"]` (earlier frames of the window), `frame_targets` holds their
        targets in the same order and every term is the mean over the supervised frames.
        `window_targets` (the targets of every frame of the window, oldest first) lets the dense head's
        loss supervise every frame the backbone saw; without it, the supervised frames.
        """
        pairs = [(outputs, targets)]
        if "frame_outputs" in outputs:
            if frame_targets is None or len(frame_targets) != len(outputs["frame_outputs"]):
                raise ValueError("frame_outputs need frame_targets, one target list per earlier frame")
            pairs = list(zip(outputs["frame_outputs"], frame_targets, strict=True)) + pairs
        per_frame = [self.layer_losses(o, t) for o, t in pairs]
        losses = {k: torch.stack([f[k] for f in per_frame]).mean() for k in per_frame[-1]}
        if "frame_embeddings" in outputs:
            losses["loss_temporal"] = temporal_consistency_loss(outputs["frame_embeddings"],
                                                                outputs.get("frame_references"))
        dense = [key for key in ("enc_logits", "enc_boxes") if key in outputs]
        if dense:
            frame_targets = [t for _, t in pairs]
            h, w = outputs[dense[0]].shape[2:4]
            cells = [[cell_assignment(t["boxes"], h, w) for t in targets] for targets in frame_targets]
            if "enc_logits" in outputs:
                losses["loss_enc_cls"] = self.encoder_class_loss(outputs["enc_logits"], frame_targets, cells)
            if "enc_boxes" in outputs:
                losses.update(self.encoder_box_loss(outputs["enc_boxes"], frame_targets, cells))
        if "dense_logits" in outputs:
            pixel_frames = window_targets if window_targets is not None else [t for _, t in pairs]
            losses.update(self.dense_loss(outputs["dense_logits"], outputs["dense_coords"], pixel_frames))
        if "teacher_keypoints" in outputs:
            losses["loss_reader_kp"] = self.reader_loss(outputs["teacher_keypoints"], targets)
        if "teacher_roi" in outputs:
            losses.update(self.roi_losses(outputs["teacher_roi"], targets))
        losses["loss"] = self.weighted_total(losses)
        return losses

    def reader_loss(self, keypoints: torch.Tensor, targets: list[dict[str, torch.Tensor]]) -> torch.Tensor:
        """The teacher-forced reader's keypoints (K, 32, 2) at every true box of the supervised frame, in
        the targets' order, against their keypoints: the L1 summed over objects / number of objects."""
        goal = torch.cat([t["keypoints"] for t in targets]).to(keypoints.device).float()  # (K, 32, 2)
        if goal.shape != keypoints.shape:
            raise ValueError(f"teacher_keypoints {tuple(keypoints.shape)} for targets of {tuple(goal.shape)}")
        return keypoint_l1(keypoints.float(), goal).sum() / num_targets_global(targets, keypoints.device)

    def roi_losses(self, roi: dict[str, torch.Tensor], targets: list[dict[str, torch.Tensor]]
                   ) -> dict[str, torch.Tensor]:
        """The RoI head's read at every true box of the supervised frame (`MOTPose.boxed_roi`, the
        targets' order; with "copies" c, each image's boxes c times over) against those objects:
        refined box L1 and 1 - GIoU, rotation PLoss to the nearest half turn (ShapeMatch-loss for
        symmetric objects; with roi_rotation "frobenius" `half_turn_frobenius`) and the half-turn
        cross-entropy (`half_turn_loss`), and with a "centre" read (roi_translation) its L1 to the read
        of the true translation's projection at the refined box (`roi_head.centre_targets`), and with
        a "log_depth" read (roi_depth) the L1 of the log of its "depth" to the true depth, and with
        "class_logits" (roi_class) their cross-entropy to the true class, each summed over the reads /
        (number of objects x c)."""
        device, copies = roi["boxes"].device, int(roi.get("copies", 1))

        def cat(key: str) -> torch.Tensor:
            return torch.cat([t[key].repeat(copies, *([1] * (t[key].dim() - 1))) for t in targets]).to(device)

        labels, boxes, R_gt = cat("labels"), cat("boxes").float(), cat("R").float()
        if roi["boxes"].shape != boxes.shape:
            raise ValueError(f"teacher_roi boxes {tuple(roi['boxes'].shape)} for targets of "
                             f"{tuple(boxes.shape)}")
        num = num_targets_global(targets, device) * copies
        R = roi["R"].float()
        box = self.box_losses(roi["boxes"], boxes, num)
        if self.roi_rotation == "frobenius":
            rotation = half_turn_frobenius(R, R_gt)  # (K,)
        else:
            rotation = self.rotation_loss(R, R_gt, labels, half_turns=True)  # (K,)
        losses = {"loss_roi_bbox": box["loss_bbox"], "loss_roi_giou": box["loss_giou"],
                  "loss_roi_rot": rotation.sum() / num,
                  "loss_roi_half_turn": self.half_turn_loss(roi["half_turn"], R, labels, R_gt, num)}
        if "centre" in roi:
            if self.image_size is None:
                raise ValueError("criterion: the RoI head's translation loss needs image_size (the size the "
                                 "targets' K refer to)")
            K = torch.cat([t["K"].expand(len(t["labels"]) * copies, 3, 3) for t in targets])
            K = K.to(device).float()  # (reads, 3, 3)
            goal = centre_targets(roi["boxes"].detach().float(), cat("t").float(), K, self.image_size)
            losses["loss_roi_trans"] = (roi["centre"].float() - goal).abs().sum() / num
        if "log_depth" in roi:
            if "depth" not in roi:
                raise ValueError("criterion: the RoI head's depth loss needs its depth in metres "
                                 "(MOTPose.boxed_roi(..., K=) gives it)")
            z_gt = cat("t")[:, 2].float().clamp(min=MIN_DEPTH)  # (reads,)
            losses["loss_roi_depth"] = (roi["depth"].float().log() - z_gt.log()).abs().sum() / num
        if "class_logits" in roi:
            read = roi["class_logits"].float()  # (reads, C)
            losses["loss_roi_cls"] = F.cross_entropy(read, labels, reduction="sum") / num
        return losses

    def layer_losses(self, outputs: dict, targets: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """The terms of one frame's outputs: the last decoder layer (with `class_error`) and each
        auxiliary layer."""
        num_boxes = num_targets_global(targets, outputs["pred_logits"].device)
        losses = self.frame_losses(outputs, targets, num_boxes, log=True)
        for i, aux in enumerate(outputs.get("aux_outputs", [])):
            losses.update({f"{k}_{i}": v for k, v in self.frame_losses(aux, targets, num_boxes).items()})
        return losses

    def weighted_total(self, losses: dict[str, torch.Tensor]) -> torch.Tensor:
        per_term = self.weights.per_term()
        total = torch.zeros((), device=self.empty_weight.device)
        for key, value in losses.items():
            if key in LOGGED_METRICS:
                continue
            total = total + per_term[base_term(key, per_term)] * value
        return total

    def frame_losses(self, outputs: dict, targets: list[dict[str, torch.Tensor]],
                     num_boxes: float, log: bool = False) -> dict[str, torch.Tensor]:
        """Losses of one decoder layer's outputs; keypoint / pose terms when the outputs carry them;
        with `log` also `class_error`."""
        indices = self.matcher(outputs, targets)
        batch_idx = torch.cat([torch.full_like(p, b) for b, (p, _) in enumerate(indices)])
        pred_idx = torch.cat([p for p, _ in indices])
        src = (batch_idx.to(outputs["pred_logits"].device), pred_idx.to(outputs["pred_logits"].device))

        def matched_target(key: str) -> torch.Tensor:
            pairs = zip(targets, indices, strict=True)
            return torch.cat([t[key][j.to(t[key].device)] for t, (_, j) in pairs])

        labels = matched_target("labels").to(src[0].device)
        losses = {"loss_ce": self.class_loss(outputs["pred_logits"], src, labels)}
        if log:
            losses["class_error"] = class_error(outputs["pred_logits"][src], labels)
        losses.update(self.box_losses(outputs["pred_boxes"][src], matched_target("boxes"), num_boxes))
        if "pred_keypoints" in outputs:
            losses.update(self.keypoint_losses(outputs["pred_keypoints"][src], matched_target("keypoints"),
                                               num_boxes))
        if "pred_R" in outputs and "pred_t" in outputs:
            losses.update(self.pose_losses(outputs["pred_R"][src], outputs["pred_t"][src], labels,
                                           matched_target("R"), matched_target("t"), num_boxes))
        if "pred_half_turn" in outputs:
            losses["loss_half_turn"] = self.half_turn_loss(outputs["pred_half_turn"][src],
                                                           outputs["pred_R"][src], labels,
                                                           matched_target("R"), num_boxes)
        return losses

    def half_turn_loss(self, logits: torch.Tensor, R: torch.Tensor, labels: torch.Tensor, tgt_R: torch.Tensor,
                       num_boxes: float) -> torch.Tensor:
        """Matched half-turn logits (K, 4) against the half turn that takes the regressed rotation
        (K, 3, 3) nearest the truth (`nearest_half_turn`, no gradient to R), the identity for
        symmetric classes: cross-entropy summed over objects / num_boxes."""
        R, tgt_R = R.detach().float(), tgt_R.to(R.device).float()
        target = nearest_half_turn(R, tgt_R).masked_fill(self.symmetric[labels], 0)  # (K,)
        return F.cross_entropy(logits.float(), target, reduction="sum") / num_boxes

    def class_loss(self, logits: torch.Tensor, src: tuple[torch.Tensor, torch.Tensor],
                   labels: torch.Tensor) -> torch.Tensor:
        """NLL over all N queries (B, N, C+1); unmatched queries are trained to the no-object class."""
        target_classes = torch.full(logits.shape[:2], self.num_classes, dtype=torch.int64,
                                    device=logits.device)  # (B, N)
        target_classes[src] = labels
        return F.cross_entropy(logits.float().transpose(1, 2), target_classes, self.empty_weight)

    def encoder_class_loss(self, enc_logits: torch.Tensor, frame_targets: list[list[dict[str, torch.Tensor]]],
                           cells: list[list[torch.Tensor]]) -> torch.Tensor:
        """Dense class NLL of encoder cells (module docstring): enc_logits (B, T, h, w, C+1), targets of
        the last F <= T frames of the window (oldest first; one dict per image each) and their
        `cell_assignment` grids (h, w) in the same layout."""
        frames = len(frame_targets)
        logits = enc_logits[:, enc_logits.shape[1] - frames:]  # (B, F, h, w, C+1)
        labels = torch.stack([torch.stack([assigned_labels(c, t["labels"], self.num_classes)
                                           for t, c in zip(targets, grids, strict=True)])
                              for targets, grids in zip(frame_targets, cells, strict=True)], dim=1)
        return F.cross_entropy(logits.float().flatten(0, 3), labels.to(logits.device).flatten(),
                               self.empty_weight)

    def encoder_box_loss(self, enc_boxes: torch.Tensor, frame_targets: list[list[dict[str, torch.Tensor]]],
                         cells: list[list[torch.Tensor]]) -> dict[str, torch.Tensor]:
        """Dense box L1 and 1 - GIoU of the boxes encoder cells propose, enc_boxes (B, T, h, w, 4),
        against the `cell_assignment` box of every covered cell, averaged over the covered cells of
        the last F <= T frames (targets and cells as in `encoder_class_loss`); 0 when no cell is covered."""
        frames = len(frame_targets)
        boxes = enc_boxes[:, enc_boxes.shape[1] - frames:].float()  # (B, F, h, w, 4)
        preds, goals = [], []
        for f, (targets, grids) in enumerate(zip(frame_targets, cells, strict=True)):
            for b, (target, index) in enumerate(zip(targets, grids, strict=True)):
                gt = target["boxes"].to(boxes.device).float()
                index = index.to(boxes.device)
                covered = index >= 0
                preds.append(boxes[b, f][covered])
                goals.append(gt[index[covered]])
        pred, goal = torch.cat(preds), torch.cat(goals)  # (K, 4)
        if len(pred) == 0:
            zero = enc_boxes.sum() * 0.0
            return {"loss_enc_bbox": zero, "loss_enc_giou": zero}
        giou = torch.diag(generalized_box_iou(box_cxcywh_to_xyxy(pred), box_cxcywh_to_xyxy(goal)))
        return {"loss_enc_bbox": F.l1_loss(pred, goal, reduction="none").sum(-1).mean(),
                "loss_enc_giou": (1.0 - giou).mean()}

    def dense_loss(self, logits: torch.Tensor, coords: torch.Tensor,
                   frame_targets: list[list[dict[str, torch.Tensor]]]) -> dict[str, torch.Tensor]:
        """The dense head's per-cell class NLL and coordinate L1 (module docstring): logits (B, T, h, w, C+1)
        and coords (B, T, h, w, 3) against the dense targets of the last F <= T frames (oldest first; one
        dict per image each, `data.dense_targets`)."""
        frames = len(frame_targets)
        logits = logits[:, logits.shape[1] - frames:].float()  # (B, F, h, w, C+1)
        coords = coords[:, coords.shape[1] - frames:].float()  # (B, F, h, w, 3)

        def stacked(key: str) -> torch.Tensor:  # (B, F, ...)
            if key not in frame_targets[0][0]:
                raise ValueError(f"the dense head's outputs need dense targets ('{key}'): build the "
                                 "training windows with dense_stride = model.dense_target_stride")
            return torch.stack([torch.stack([t[key] for t in targets]) for targets in frame_targets],
                               dim=1).to(logits.device)

        labels = stacked("dense_labels").long()  # (B, F, h, w)
        if labels.shape[2:] != logits.shape[2:4]:
            raise ValueError(f"dense targets of {labels.shape[3]}x{labels.shape[2]} cells for a dense head "
                             f"map of {logits.shape[3]}x{logits.shape[2]}: the targets' stride must be the "
                             "model's dense_target_stride")
        return dense_losses(logits, coords, labels, stacked("dense_coords"), stacked("dense_coord_mask"),
                            self.symmetric)

    def box_losses(self, boxes: torch.Tensor, tgt_boxes: torch.Tensor,
                   num_boxes: float) -> dict[str, torch.Tensor]:
        """Matched boxes (K, 4) vs targets (K, 4), both cxcywh normalised: L1 and 1 - GIoU."""
        boxes, tgt_boxes = boxes.float(), tgt_boxes.to(boxes.device).float()
        l1 = F.l1_loss(boxes, tgt_boxes, reduction="none").sum() / num_boxes
        giou = torch.diag(generalized_box_iou(box_cxcywh_to_xyxy(boxes), box_cxcywh_to_xyxy(tgt_boxes)))
        return {"loss_bbox": l1, "loss_giou": (1.0 - giou).sum() / num_boxes}

    def keypoint_losses(self, kp: torch.Tensor, tgt_kp: torch.Tensor,
                        num_boxes: float) -> dict[str, torch.Tensor]:
        """Matched keypoints (K, 32, 2) vs targets: per-point L1 and the cross-ratio consistency loss."""
        kp, tgt_kp = kp.float(), tgt_kp.to(kp.device).float()
        l1 = keypoint_l1(kp, tgt_kp)  # (K,)
        cr = cross_ratio_loss(kp, self.cr_min_edge)  # (K,)
        return {"loss_kp": l1.sum() / num_boxes, "loss_cr": cr.sum() / num_boxes}

    def pose_losses(self, R: torch.Tensor, t: torch.Tensor, labels: torch.Tensor, tgt_R: torch.Tensor,
                    tgt_t: torch.Tensor, num_boxes: float) -> dict[str, torch.Tensor]:
        """Translation L2 (K, 3) and rotation PLoss / SLoss (K, 3, 3) chosen by the class's symmetry."""
        R, t = R.float(), t.float()
        tgt_R, tgt_t = tgt_R.to(R.device).float(), tgt_t.to(R.device).float()
        loss_t = (t - tgt_t).pow(2).sum(-1)  # (K,)
        loss_rot = self.rotation_loss(R, tgt_R, labels, self.rotation_half_turns)  # (K,)
        return {"loss_t": loss_t.sum() / num_boxes, "loss_rot": loss_rot.sum() / num_boxes}

    def rotation_loss(self, R: torch.Tensor, tgt_R: torch.Tensor, labels: torch.Tensor,
                      half_turns: bool) -> torch.Tensor:
        """(K,) rotation loss of rotations (K, 3, 3) against the truth by each class's symmetry: PLoss
        (with `half_turns`, to the nearest half turn of the truth: `half_turn_ploss`) for non-symmetric
        objects, the ShapeMatch-loss for symmetric ones, on their model points."""
        points = self.model_points[labels]  # (K, P, 3)
        sym = self.symmetric[labels]  # (K,)
        loss_rot = torch.zeros(len(labels), device=R.device)
        if (~sym).any():
            pose_loss = half_turn_ploss if half_turns else ploss
            loss_rot[~sym] = pose_loss(R[~sym], tgt_R[~sym], points[~sym])
        if sym.any():
            loss_rot[sym] = sloss(R[sym], tgt_R[sym], points[sym])
        return loss_rot


def temporal_consistency_loss(embeddings: torch.Tensor,
                              references: torch.Tensor | None = None) -> torch.Tensor:
    """(B, T, N, d) object embeddings of a window -> mean squared change between consecutive frames.

    Slot n of one frame is compared with slot n of the previous frame (learned queries keep their
    slots). With query selection, whose slots follow the encoder's scores, pass the reference boxes
    (B, T, N, 4): each object is then compared with the previous frame's object whose reference
    centre is nearest.
    """
    if embeddings.shape[1] < 2:
        return embeddings.sum() * 0.0
    previous = embeddings[:, :-1]  # (B, T-1, N, d)
    if references is not None:
        centres = references[..., :2].detach().float()  # (B, T, N, 2)
        nearest = torch.cdist(centres[:, 1:], centres[:, :-1]).argmin(-1)  # (B, T-1, N)
        previous = previous.gather(2, nearest[..., None].expand(-1, -1, -1, embeddings.shape[-1]))
    return (embeddings[:, 1:] - previous).float().pow(2).mean()
