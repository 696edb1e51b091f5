"""Turning raw model outputs into detections: scores, known-object filtering, pixel units.

`apply_known_objects` is shared by evaluation, the streaming predictor and the ROS node: when the
objects in the scene are known (a list of object ids, with repetition for several instances),
other classes cannot be predicted and no class gets more instances than listed.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
import torch

from motpose_core.model.matcher import box_cxcywh_to_xyxy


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


def postprocess(outputs: dict, image_size: tuple[int, int], score_threshold: float = 0.5,
                known: Counter | None = None) -> list[list[Detection]]:
    """Batched outputs -> per image the detections with score >= threshold, best first.

    `image_size` (W, H) is the size of the images the pixel coordinates refer to.
    """
    w, h = image_size
    scale = torch.tensor([w, h], dtype=torch.float32)
    probs = outputs["pred_logits"].detach().float().softmax(-1).cpu()  # (B, N, C+1)
    boxes = box_cxcywh_to_xyxy(outputs["pred_boxes"].detach().float().cpu()) * scale.repeat(2)  # (B, N, 4)
    keypoints = outputs["pred_keypoints"].detach().float().cpu() * scale - 0.5  # (B, N, 32, 2) pixel centres
    R = outputs["pred_R"].detach().double().cpu().numpy()  # (B, N, 3, 3)
    t = outputs["pred_t"].detach().double().cpu().numpy()  # (B, N, 3)
    results = []
    for b in range(probs.shape[0]):
        keep, labels = apply_known_objects(probs[b], known)
        scores = probs[b].gather(1, labels[:, None]).squeeze(1)  # (N,)
        chosen = torch.nonzero(keep & (scores >= score_threshold)).flatten()
        chosen = chosen[scores[chosen].argsort(descending=True)]
        results.append([
            Detection(obj_id=int(labels[q]) + 1, score=float(scores[q]), R=R[b, q].copy(), t=t[b, q].copy(),
                      box_xyxy=boxes[b, q].double().numpy(), keypoints=keypoints[b, q].double().numpy(),
                      query=int(q))
            for q in chosen.tolist()
        ])
    return results
