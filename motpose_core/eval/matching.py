"""Matching predictions to ground truth in one frame, with the visibility rule.

Rule (one prediction per ground-truth instance at most, same class): predictions are taken in
order of decreasing score; each takes, among the still unmatched ground-truth instances of its
class whose box overlaps its own by IoU > `min_iou`, the one with the highest IoU (ties: the
closest translation). Because the order is by score, the matches of the predictions above a
score threshold are the same whether or not the lower-scored predictions take part.

Visibility rule (the paper evaluates objects with >= 30 % visibility): ground truth below
`min_visib` is matched like any other instance but then ignored, together with the predictions it
took, so detecting a barely visible object is neither rewarded nor punished.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


def xywh_to_xyxy(box: np.ndarray) -> np.ndarray:
    """(..., 4) x, y, w, h boxes to x0, y0, x1, y1."""
    box = np.asarray(box, dtype=np.float64)
    return np.concatenate([box[..., :2], box[..., :2] + box[..., 2:]], axis=-1)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P, G) IoU between boxes a (P, 4) and b (G, 4), both x0, y0, x1, y1."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lo = np.maximum(a[:, None, :2], b[None, :, :2])  # (P, G, 2)
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])  # (P, G, 2)
    inter = np.clip(hi - lo, 0.0, None).prod(axis=-1)  # (P, G)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0.0, None).prod(axis=-1)  # (P,)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0.0, None).prod(axis=-1)  # (G,)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def greedy_match(pred_ids: np.ndarray, scores: np.ndarray, pred_boxes: np.ndarray, pred_t: np.ndarray,
                 gt_ids: np.ndarray, gt_boxes: np.ndarray, gt_t: np.ndarray,
                 min_iou: float = 0.0) -> np.ndarray:
    """(P,) index of the ground-truth instance each prediction takes, -1 for none (see module doc)."""
    pred_ids = np.asarray(pred_ids).reshape(-1)
    gt_ids = np.asarray(gt_ids).reshape(-1)
    assignment = np.full(pred_ids.size, -1, dtype=np.int64)
    if pred_ids.size == 0 or gt_ids.size == 0:
        return assignment
    iou = box_iou(pred_boxes, gt_boxes)  # (P, G)
    dist = np.linalg.norm(np.asarray(pred_t).reshape(-1, 1, 3) - np.asarray(gt_t).reshape(1, -1, 3), axis=-1)
    taken = np.zeros(gt_ids.size, dtype=bool)
    for p in np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable"):
        candidates = np.nonzero((gt_ids == pred_ids[p]) & ~taken & (iou[p] > min_iou))[0]
        if candidates.size == 0:
            continue
        best = candidates[np.lexsort((dist[p, candidates], -iou[p, candidates]))[0]]
        assignment[p] = best
        taken[best] = True
    return assignment


@dataclass
class FrameMatch:
    """The outcome of matching one frame (all lists hold indices into the frame's inputs)."""

    pairs: list[tuple[int, int]] = field(default_factory=list)  # (prediction, gt): scored, visible gt
    missed_gt: list[int] = field(default_factory=list)  # visible gt without a scored prediction
    false_positives: list[int] = field(default_factory=list)  # scored predictions matching nothing
    ignored_predictions: list[int] = field(default_factory=list)  # took a low-visibility gt (any score)
    visible_gt: list[int] = field(default_factory=list)


def match_frame(pred_ids: Sequence[int], scores: Sequence[float], pred_boxes: np.ndarray, pred_t: np.ndarray,
                gt_ids: Sequence[int], gt_boxes: np.ndarray, gt_t: np.ndarray, visib: Sequence[float],
                min_visib: float = 0.3, score_threshold: float = 0.5, min_iou: float = 0.0) -> FrameMatch:
    """Match one frame and sort the outcome into pairs, misses, false positives and ignored ones.

    Only predictions with score >= `score_threshold` count as detections; lower-scored ones take
    part in the matching (so they are recognised when they fall on ignored ground truth) but never
    become pairs or false positives.
    """
    scores_arr = np.asarray(scores, dtype=np.float64).reshape(-1)
    visible = np.asarray(visib, dtype=np.float64).reshape(-1) >= min_visib  # (G,)
    assignment = greedy_match(np.asarray(pred_ids), scores_arr, pred_boxes, pred_t,
                              np.asarray(gt_ids), gt_boxes, gt_t, min_iou)
    out = FrameMatch(visible_gt=[int(g) for g in np.nonzero(visible)[0]])
    matched_gt = set()
    for p, g in enumerate(assignment):
        if g >= 0 and not visible[g]:
            out.ignored_predictions.append(p)
        elif scores_arr[p] < score_threshold:
            continue
        elif g >= 0:
            out.pairs.append((p, int(g)))
            matched_gt.add(int(g))
        else:
            out.false_positives.append(p)
    out.missed_gt = [g for g in out.visible_gt if g not in matched_gt]
    return out
