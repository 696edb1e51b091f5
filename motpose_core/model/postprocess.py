"""Turning raw model outputs into detections: scores, duplicate suppression, known-object filtering,
pixel units.

`apply_known_objects` is shared by evaluation, the streaming predictor and the ROS node: when the
objects in the scene are known (a list of object ids, with repetition for several instances),
other classes cannot be predicted and no class gets more instances than listed.

`suppress_duplicates` removes the duplicates an under-trained DETR gives (several queries on one
object): among detections of the same class whose 2-D boxes overlap with IoU above
`DUPLICATE_IOU` (0.5), only the highest-scoring one stays (greedy class-wise non-maximum
suppression; ties go to the lower query index, so the result is deterministic). Distinct objects of
one class rarely overlap that much: their visible boxes differ. `postprocess` applies it after the
score threshold and before the known-object limits, so a duplicate never takes an instance slot.

`turned_rotations` is the detections' rotation: the regressed one, turned by the most likely half
turn where the model classifies it (`model.half_turn_class`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
import torch

from motpose_core.geometry import HALF_TURNS
from motpose_core.model.matcher import box_cxcywh_to_xyxy, box_iou

DUPLICATE_IOU = 0.5  # same-class boxes overlapping more than this are one object


@dataclass
class Detection:
    """One detected object in one image; pixels refer to the image the caller passed in."""

    obj_id: int
    score: float
    R: np.ndarray  # (3, 3) model -> camera rotation
    t: np.ndarray  # (3,) metres
    box_xyxy: np.ndarray  # (4,) pixels
    keypoints: np.ndarray  # (32, 2) pixels
    query: int
    pose_source: str = "regressed"  # "regressed" or "pnp"
    pnp_failed: bool = False  # PnP was asked for but failed: R, t are the regressed pose


Mask = torch.Tensor | np.ndarray


def apply_known_objects(probs: torch.Tensor | np.ndarray, known: Counter | None) -> tuple[Mask, Mask]:
    """probs (N, C+1) (last = no object) -> (keep (N,) bool, labels (N,) class index = obj_id - 1).

    Without `known`, every query keeps its most probable object class. With `known`
    (Counter obj_id -> count), classes not listed are removed before the argmax and each class keeps
    only its `count` highest-scoring queries. Returns numpy arrays for numpy input, else tensors.
    """
    is_numpy = isinstance(probs, np.ndarray)
    p = torch.as_tensor(probs)[:, :-1]  # (N, C) object classes only
    n, c = p.shape
    if known is None:
        return _like(torch.ones(n, dtype=torch.bool), is_numpy), _like(p.argmax(-1), is_numpy)
    allowed = torch.zeros(c, dtype=torch.bool)
    for obj_id, count in known.items():
        if not 1 <= int(obj_id) <= c:
            raise ValueError(f"known object id {obj_id} is outside the model's classes 1..{c}")
        allowed[int(obj_id) - 1] = count > 0
    masked = p.masked_fill(~allowed, -1.0)  # (N, C)
    scores, labels = masked.max(-1)  # (N,), (N,)
    keep = allowed.any().expand(n).clone()
    for cls in labels.unique().tolist():
        idx = torch.nonzero(labels == cls).flatten()
        order = idx[scores[idx].argsort(descending=True)]
        keep[order[int(known.get(cls + 1, 0)):]] = False
    return _like(keep, is_numpy), _like(labels, is_numpy)


def _like(x: torch.Tensor, is_numpy: bool) -> Mask:
    return x.cpu().numpy() if is_numpy else x


def suppress_duplicates(boxes: torch.Tensor, labels: torch.Tensor, scores: torch.Tensor,
                        iou_threshold: float = DUPLICATE_IOU) -> torch.Tensor:
    """Class-wise greedy NMS: xyxy boxes (n, 4), labels (n,), scores (n,) -> indices of the kept
    detections (k,), best first. A detection is dropped when a kept one of its class with a higher
    score (equal: a lower index) overlaps its box with IoU > `iou_threshold`."""
    order = torch.sort(scores, descending=True, stable=True).indices  # (n,)
    iou, _ = box_iou(boxes[order].float(), boxes[order].float())  # (n, n)
    sorted_labels = labels[order]
    duplicate = (iou > iou_threshold) & (sorted_labels[:, None] == sorted_labels[None, :])  # (n, n)
    keep = torch.ones(len(order), dtype=torch.bool)
    for i in range(len(order)):
        if keep[i]:
            keep[i + 1:] &= ~duplicate[i, i + 1:]
    return order[keep]


def turned_rotations(outputs: dict) -> np.ndarray:
    """Batched outputs -> (B, N, 3, 3) float64 rotations: pred_R, turned by the half turn of the largest
    of its pred_half_turn logits (B, N, 4) where the outputs hold them."""
    R = outputs["pred_R"].detach().double().cpu().numpy()  # (B, N, 3, 3)
    if "pred_half_turn" not in outputs:
        return R
    return R @ HALF_TURNS[outputs["pred_half_turn"].detach().argmax(-1).cpu().numpy()]


def postprocess(outputs: dict, image_size: tuple[int, int], score_threshold: float = 0.5,
                known: Counter | None = None, duplicate_iou: float | None = DUPLICATE_IOU
                ) -> list[list[Detection]]:
    """Batched outputs -> per image the detections with score >= threshold, best first.

    `image_size` (W, H) is the size of the images the pixel coordinates refer to. Duplicates (same
    class, box IoU > `duplicate_iou`) are suppressed before the known-object limits apply; None or
    1 keeps every query.
    """
    w, h = image_size
    scale = torch.tensor([w, h], dtype=torch.float32)
    probs = outputs["pred_logits"].detach().float().softmax(-1).cpu()  # (B, N, C+1)
    boxes = box_cxcywh_to_xyxy(outputs["pred_boxes"].detach().float().cpu()) * scale.repeat(2)  # (B, N, 4)
    keypoints = outputs["pred_keypoints"].detach().float().cpu() * scale - 0.5  # (B, N, 32, 2) pixel centres
    R = turned_rotations(outputs)  # (B, N, 3, 3)
    t = outputs["pred_t"].detach().double().cpu().numpy()  # (B, N, 3)
    results = []
    for b in range(probs.shape[0]):
        _, labels = apply_known_objects(probs[b], known)  # (N,) the known classes' argmax
        scores = probs[b].gather(1, labels[:, None]).squeeze(1)  # (N,)
        chosen = torch.nonzero(scores >= score_threshold).flatten()
        if duplicate_iou is not None and duplicate_iou < 1.0:
            kept = suppress_duplicates(boxes[b, chosen], labels[chosen], scores[chosen], duplicate_iou)
            chosen = chosen[kept]
        keep, _ = apply_known_objects(probs[b, chosen], known)  # instance limits among the survivors
        chosen = chosen[keep]
        chosen = chosen[torch.sort(scores[chosen], descending=True, stable=True).indices]
        results.append([
            Detection(obj_id=int(labels[q]) + 1, score=float(scores[q]), R=R[b, q].copy(), t=t[b, q].copy(),
                      box_xyxy=boxes[b, q].double().numpy(), keypoints=keypoints[b, q].double().numpy(),
                      query=int(q))
            for q in chosen.tolist()
        ])
    return results
