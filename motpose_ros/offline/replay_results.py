"""Results of `motpose replay`: the node's recorded Detection3DArray / Detection2DArray messages
decoded back into predictions (`motpose_ros.runtime.messages.detection_from_msg`), keyed by
(split, scene_id, im_id), with the bag's ground truth; written as a BOP results CSV and evaluated
(`motpose_core.eval`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from motpose_core.catalog import ObjectCatalog
from motpose_core.data.types import Frame, Sequence
from motpose_ros.offline.bag.convert import META_PREFIX, annotations_from_msgs, frame_im_id
from motpose_ros.offline.bag.frames import BagInput, InputFrame, header_ns


def frame_keys(inp: BagInput, stamp: int, index: int) -> tuple[str, int, int]:
    """(split, scene_id, im_id) of an image: from the metadata our converter writes, else the index."""
    c = inp.custom
    split = c.get(f"{META_PREFIX}split", inp.path.name)
    try:
        scene_id = int(c.get(f"{META_PREFIX}scene_id", "0"))
        fps, start = float(c[f"{META_PREFIX}fps"]), int(c[f"{META_PREFIX}start_ns"])
        return split, scene_id, frame_im_id(stamp, fps, start)
    except (KeyError, ValueError):
        return split, 0, index


def predictions_from_msgs(det3d, det2d, catalog: ObjectCatalog, seconds: float) -> list:
    """Predictions (pose, score, box) rebuilt from the node's Detection3DArray and Detection2DArray."""
    from motpose_core.eval.prediction import Prediction
    from motpose_ros.runtime.messages import detection_from_msg

    boxes = {}
    for d in det2d.detections if det2d is not None else ():
        cx, cy, w, h = d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y
        boxes[d.id] = np.array([cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0])
    out = []
    for det in det3d.detections:
        pose = detection_from_msg(det, catalog)
        if pose is not None:
            out.append(Prediction(pose.obj_id, pose.score, pose.R, pose.t, boxes.get(det.id), float(seconds)))
    return out


class Results:
    """Collects, per processed image, its key, the ground truth and the predictions."""

    def __init__(self, inp: BagInput, catalog: ObjectCatalog) -> None:
        self.inp, self.catalog = inp, catalog
        self.predictions: dict[tuple[str, int, int], list] = {}
        self.frames: list[Frame] = []
        self.split = ""
        self.scene_id = 0

    def add(self, frame: InputFrame, K: np.ndarray, det3d, det2d, seconds: float) -> int:
        stamp = header_ns(frame.msg)
        key = frame_keys(self.inp, stamp, frame.index)
        self.split, self.scene_id = key[0], key[1]
        preds = predictions_from_msgs(det3d, det2d, self.catalog, seconds)
        self.predictions[key] = preds
        gt = self.inp.gt3d.get(stamp)
        if gt is not None:
            objects = annotations_from_msgs(gt, self.inp.gt2d.get(stamp), self.catalog)
            size = (int(frame.rgb.shape[1]), int(frame.rgb.shape[0]))
            self.frames.append(Frame(key[1], key[2], self.inp.path, np.asarray(K), size, objects=objects))
        return len(preds)

    def write_csv(self, path: Path) -> None:
        from motpose_core.eval.results_csv import write_results_csv

        write_results_csv(path, {(k[1], k[2]): v for k, v in self.predictions.items()})

    def evaluate(self, skip_first: int, score_threshold: float) -> dict | None:
        if not self.frames:
            return None
        from motpose_core.eval.evaluator import evaluate_predictions

        seq = Sequence(self.inp.path, self.split, self.scene_id, self.frames)
        return evaluate_predictions(
            [seq], self.predictions, self.catalog, skip_first=skip_first, score_threshold=score_threshold
        )
