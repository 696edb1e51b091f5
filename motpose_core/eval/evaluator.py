"""Evaluation of per-frame predictions against ground truth: the numbers of the paper's tables.

`evaluate_predictions` is the one entry point (used by `motpose evaluate`, training validation and
replay). It skips the first `skip_first` frames of each sequence (the paper: T-1), matches each
frame (see `matching`), ignores ground truth under `min_visib` with the predictions it took, and
returns a JSON-ready dict:
- `pose`: per object AUC of ADD-S and ADD(-S) at 0.1 m and at 10 % of the diameter (Table I), the
  mean row (average of the per-object values), the pooled "all" row, and the accuracy curves;
- `cardinality`: CE and FN per split and for all (Tables II, III; see `cardinality`);
- `coco`: box AP@[.5:.95], AP50, AP75, AR@[.5:.95] (Table IV).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from collections.abc import Sequence as Seq
from typing import Any

import numpy as np
from tqdm import tqdm

from motpose_core.catalog import ObjectCatalog
from motpose_core.data.types import Frame, ObjectAnnotation, Sequence
from motpose_core.eval.cardinality import CardinalityAccumulator
from motpose_core.eval.coco import CocoAccumulator
from motpose_core.eval.matching import match_frame, xywh_to_xyxy
from motpose_core.eval.metrics import accuracy_curve, add, adds, vocap_auc
from motpose_core.geometry import project_model

FrameKey = tuple[str, int, int]  # (split, scene_id, im_id)
AUC_THRESHOLD_M = 0.1
DIAMETER_FRACTION = 0.1
POSE_COLUMNS = ("adds", "add_or_adds", "adds_01d", "add_or_adds_01d")  # ADD-S, ADD(-S), both @0.1d
GT_BOXES = ("visib", "obj")


def frame_key(sequence: Sequence, frame: Frame) -> FrameKey:
    """The key predictions are stored under for one frame."""
    return (str(sequence.split), int(frame.scene_id), int(frame.im_id))


def _clip_box(box: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    return np.clip(np.asarray(box, dtype=np.float64), 0.0, [w, h, w, h])


def _gt_box(obj: ObjectAnnotation, kind: str, size: tuple[int, int]) -> np.ndarray:
    """(4,) x0, y0, x1, y1 of the visible box or of the whole object's box clipped to the image."""
    box = obj.bbox_visib if kind == "visib" else obj.bbox_obj
    return _clip_box(xywh_to_xyxy(np.asarray(box, dtype=np.float64)), size)


def _pred_box(pred: Any, points: np.ndarray, frame: Frame) -> np.ndarray:
    """The prediction's box, or the box of its model points projected with its pose."""
    if getattr(pred, "box_xyxy", None) is not None:
        return np.asarray(pred.box_xyxy, dtype=np.float64).reshape(4)
    cam_z = (points @ np.asarray(pred.R).T)[:, 2] + float(np.asarray(pred.t).reshape(3)[2])
    if np.any(cam_z <= 1e-6):
        return np.zeros(4)
    uv = project_model(points, pred.R, pred.t, frame.K)  # (n, 2)
    return _clip_box(np.concatenate([uv.min(axis=0), uv.max(axis=0)]), frame.image_size)


class _PoseRecords:
    """One row per evaluated ground-truth instance: object id and its ADD-S / ADD errors (inf: missed)."""

    def __init__(self) -> None:
        self.obj_ids: list[int] = []
        self.adds: list[float] = []
        self.add: list[float] = []

    def append(self, obj_id: int, adds_err: float, add_err: float) -> None:
        self.obj_ids.append(int(obj_id))
        self.adds.append(adds_err)
        self.add.append(add_err)

    def table(self, catalog: ObjectCatalog) -> dict:
        ids = np.asarray(self.obj_ids, dtype=np.int64)
        e_adds = np.asarray(self.adds, dtype=np.float64)
        e_add = np.asarray(self.add, dtype=np.float64)
        symmetric = np.array([catalog[int(i)].symmetric for i in ids], dtype=bool)
        e_add_or_adds = np.where(symmetric, e_adds, e_add)  # ADD(-S)
        d01 = np.array([DIAMETER_FRACTION * catalog[int(i)].diameter_m for i in ids], dtype=np.float64)
        rows = []
        for obj_id in sorted(set(self.obj_ids)):
            sel = ids == obj_id
            info = catalog[obj_id]
            thr = DIAMETER_FRACTION * info.diameter_m
            rows.append({
                "obj_id": obj_id, "name": info.name, "symmetric": info.symmetric,
                "instances": int(sel.sum()), "detected": int(np.isfinite(e_adds[sel]).sum()),
                "adds": vocap_auc(e_adds[sel], AUC_THRESHOLD_M),
                "add_or_adds": vocap_auc(e_add_or_adds[sel], AUC_THRESHOLD_M),
                "adds_01d": vocap_auc(e_adds[sel], thr),
                "add_or_adds_01d": vocap_auc(e_add_or_adds[sel], thr),
            })
        mean = {c: (float(np.mean([r[c] for r in rows])) if rows else None) for c in POSE_COLUMNS}
        pooled = {
            "instances": int(ids.size), "detected": int(np.isfinite(e_adds).sum()),
            "adds": vocap_auc(e_adds, AUC_THRESHOLD_M),
            "add_or_adds": vocap_auc(e_add_or_adds, AUC_THRESHOLD_M),
            # per-instance thresholds: errors in units of 10 % of the diameter, curve up to 1
            "adds_01d": vocap_auc(e_adds / d01, 1.0) if ids.size else 0.0,
            "add_or_adds_01d": vocap_auc(e_add_or_adds / d01, 1.0) if ids.size else 0.0,
        }
        thresholds = np.linspace(0.0, AUC_THRESHOLD_M, 101)
        curve = {"thresholds_m": thresholds.tolist(), "adds": accuracy_curve(e_adds, thresholds).tolist(),
                 "add_or_adds": accuracy_curve(e_add_or_adds, thresholds).tolist()}
        return {"per_object": rows, "mean": mean, "all": pooled, "curve": curve}


def _check_sequences(sequences: Seq[Sequence]) -> None:
    seen: dict[tuple[str, int], str] = {}
    for seq in sequences:
        key = (str(seq.split), int(seq.scene_id))
        if key in seen:
            raise ValueError(f"{seq.path}: split {key[0]!r} scene {key[1]} also comes from {seen[key]}; "
                             "predictions are keyed by (split, scene_id, im_id)")
        seen[key] = str(seq.path)


def _check_predictions(predictions: Mapping[FrameKey, Iterable[Any]], catalog: ObjectCatalog) -> None:
    known = set(catalog.ids)
    for key, preds in predictions.items():
        for p in preds:
            if int(p.obj_id) not in known:
                raise ValueError(f"prediction for frame {key} has object id {p.obj_id}, not in the catalogue "
                                 f"{catalog.source} (ids {min(known)}..{max(known)})")


def evaluate_predictions(sequences: Seq[Sequence], predictions: Mapping[FrameKey, Iterable[Any]],
                         catalog: ObjectCatalog, skip_first: int = 7, min_visib: float = 0.3,
                         score_threshold: float = 0.5, min_iou: float = 0.0, num_points: int = 1000,
                         gt_box: str = "visib", progress: bool = False) -> dict:
    """Score predictions per frame key (see `frame_key`) against the sequences' ground truth.

    Predictions are `Prediction`s or anything with `obj_id, score, R, t` (metres) and optionally
    `box_xyxy` in the frame's pixels (the model's `Detection`). Without a box, the box of the
    projected model points is used; `gt_box` says which ground-truth box ("visib": the visible
    part, as the model predicts; "obj": the whole object, as projected boxes are) the boxes are
    compared with, for matching and COCO. `score_threshold` selects the detections for the pose
    and set metrics; COCO uses every prediction with its score. Read the sequences with
    `min_visib=0` so low-visibility objects can be ignored rather than counted as false positives.
    """
    if gt_box not in GT_BOXES:
        raise ValueError(f"gt_box must be one of {GT_BOXES}, got {gt_box!r}")
    if skip_first < 0:
        raise ValueError(f"skip_first must be >= 0, got {skip_first}")
    _check_sequences(sequences)
    _check_predictions(predictions, catalog)
    pose = _PoseRecords()
    sets = CardinalityAccumulator()
    coco = CocoAccumulator()
    total = sum(len(s.frames) for s in sequences)
    evaluated = 0
    used_keys: set[FrameKey] = set()
    bar = tqdm(total=total, desc="evaluate", unit="frame", disable=not progress)
    for seq in sequences:
        for index, frame in enumerate(seq.frames):
            bar.update(1)
            if index < skip_first:
                continue
            key = frame_key(seq, frame)
            used_keys.add(key)
            _evaluate_frame(seq.split, frame, list(predictions.get(key, [])), catalog, pose, sets, coco,
                            min_visib, score_threshold, min_iou, num_points, gt_box)
            evaluated += 1
    bar.close()
    return {
        "settings": {"skip_first": skip_first, "min_visib": min_visib, "score_threshold": score_threshold,
                     "min_iou": min_iou, "num_points": num_points, "gt_box": gt_box,
                     "auc_threshold_m": AUC_THRESHOLD_M, "diameter_fraction": DIAMETER_FRACTION},
        "frames": {"sequences": len(sequences), "total": total, "evaluated": evaluated,
                   "prediction_frames_unused": len(set(predictions) - used_keys)},
        "pose": pose.table(catalog),
        "cardinality": sets.summary(),
        "coco": coco.compute(),
    }


def _evaluate_frame(split: str, frame: Frame, preds: list[Any], catalog: ObjectCatalog, pose: _PoseRecords,
                    sets: CardinalityAccumulator, coco: CocoAccumulator, min_visib: float,
                    score_threshold: float, min_iou: float, num_points: int, gt_box: str) -> None:
    gts = frame.objects
    points = {o: catalog.model_points(o, num_points) for o in {int(p.obj_id) for p in preds}
              | {int(g.obj_id) for g in gts}}
    pred_boxes = np.array([_pred_box(p, points[int(p.obj_id)], frame) for p in preds]).reshape(-1, 4)
    gt_boxes = np.array([_gt_box(g, gt_box, frame.image_size) for g in gts]).reshape(-1, 4)
    match = match_frame([int(p.obj_id) for p in preds], [float(p.score) for p in preds], pred_boxes,
                        np.array([np.asarray(p.t).reshape(3) for p in preds]).reshape(-1, 3),
                        [int(g.obj_id) for g in gts], gt_boxes,
                        np.array([np.asarray(g.t).reshape(3) for g in gts]).reshape(-1, 3),
                        [float(g.visib_fract) for g in gts], min_visib, score_threshold, min_iou)
    for p, g in match.pairs:
        pts, pr, gt = points[int(gts[g].obj_id)], preds[p], gts[g]
        pose.append(gt.obj_id, adds(pts, pr.R, pr.t, gt.R, gt.t), add(pts, pr.R, pr.t, gt.R, gt.t))
    for g in match.missed_gt:
        pose.append(gts[g].obj_id, np.inf, np.inf)
    detected = [p for p, _ in match.pairs] + match.false_positives
    visible_ids = [int(gts[g].obj_id) for g in match.visible_gt]
    sets.add_frame(split, [int(preds[p].obj_id) for p in detected], visible_ids)
    ignored = set(match.ignored_predictions)
    kept = [p for p in range(len(preds)) if p not in ignored]
    coco.add_frame(frame.image_size[0], frame.image_size[1], visible_ids,
                   gt_boxes[match.visible_gt], [int(preds[p].obj_id) for p in kept], pred_boxes[kept],
                   [float(preds[p].score) for p in kept])
