"""Hungarian matching of predicted object queries to ground-truth objects (DETR / YOLOPose).

As in the paper, the matching cost uses only the class probability and the 2-D box:
cost = -w_class * p(class) + w_bbox * L1(box) - w_giou * GIoU(box), weights 1 / 5 / 2 (DETR).
The box helpers (cxcywh <-> xyxy, IoU, generalised IoU) live here too because the matcher and the
criterion are their only users.
"""

from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment


def box_cxcywh_to_xyxy(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 4) cx, cy, w, h -> (..., 4) x0, y0, x1, y1."""
    cx, cy, w, h = boxes.unbind(-1)
    return torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=-1)


def box_area(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyxy -> (...) area."""
    return (boxes[..., 2] - boxes[..., 0]) * (boxes[..., 3] - boxes[..., 1])


def box_iou(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairwise IoU and union of xyxy boxes a (n, 4) and b (m, 4): two (n, m) tensors."""
    lt = torch.max(a[:, None, :2], b[None, :, :2])  # (n, m, 2)
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])  # (n, m, 2)
    inter = (rb - lt).clamp(min=0).prod(-1)  # (n, m)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return inter / union.clamp(min=1e-12), union


def paired_box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of paired cxcywh boxes a (M, 4) and b (M, 4): (M,)."""
    return torch.diagonal(box_iou(box_cxcywh_to_xyxy(a), box_cxcywh_to_xyxy(b))[0])


def generalized_box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise generalised IoU (Rezatofighi et al. 2019) of xyxy boxes a (n, 4), b (m, 4): (n, m)."""
    iou, union = box_iou(a, b)
    lt = torch.min(a[:, None, :2], b[None, :, :2])
    rb = torch.max(a[:, None, 2:], b[None, :, 2:])
    hull = (rb - lt).clamp(min=0).prod(-1)  # (n, m)
    return iou - (hull - union) / hull.clamp(min=1e-12)


class HungarianMatcher:
    """One-to-one assignment of the N predictions of each image to its M ground-truth objects."""

    def __init__(self, cost_class: float = 1.0, cost_bbox: float = 5.0, cost_giou: float = 2.0) -> None:
        if cost_class == 0 and cost_bbox == 0 and cost_giou == 0:
            raise ValueError("matcher: all matching costs are zero")
        self.cost_class = cost_class
        self.cost_bbox = cost_bbox
        self.cost_giou = cost_giou

    @torch.no_grad()
    def cost_matrix(self, logits: torch.Tensor, boxes: torch.Tensor, labels: torch.Tensor,
                    tgt_boxes: torch.Tensor) -> torch.Tensor:
        """(N, M) matching cost of one image: logits (N, C+1), boxes (N, 4), labels (M,), tgt_boxes (M, 4)."""
        prob = logits.float().softmax(-1)  # (N, C+1)
        tgt_boxes = tgt_boxes.to(boxes.device)
        c_class = -prob[:, labels.to(logits.device)]  # (N, M)
        c_bbox = torch.cdist(boxes.float(), tgt_boxes.float(), p=1)  # (N, M)
        xyxy, tgt_xyxy = box_cxcywh_to_xyxy(boxes.float()), box_cxcywh_to_xyxy(tgt_boxes.float())
        c_giou = -generalized_box_iou(xyxy, tgt_xyxy)  # (N, M)
        return self.cost_class * c_class + self.cost_bbox * c_bbox + self.cost_giou * c_giou

    @torch.no_grad()
    def __call__(self, outputs: dict[str, torch.Tensor],
                 targets: list[dict[str, torch.Tensor]]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Match `pred_logits (B, N, C+1)` / `pred_boxes (B, N, 4)` to B target dicts (`labels`, `boxes`).

        Returns B pairs (pred_idx (K,), tgt_idx (K,)) of int64 tensors, K = min(N, M), sorted by pred_idx.
        """
        logits, boxes = outputs["pred_logits"], outputs["pred_boxes"]
        result = []
        for b, tgt in enumerate(targets):
            if len(tgt["labels"]) == 0:
                empty = torch.empty(0, dtype=torch.int64)
                result.append((empty, empty))
                continue
            cost = self.cost_matrix(logits[b], boxes[b], tgt["labels"], tgt["boxes"]).cpu()
            if not torch.isfinite(cost).all():
                raise FloatingPointError("matcher: the matching cost has NaN or inf values (diverged?)")
            rows, cols = linear_sum_assignment(cost.numpy())
            result.append((torch.as_tensor(rows, dtype=torch.int64),
                           torch.as_tensor(cols, dtype=torch.int64)))
        return result
