"""COCO box metrics (AP@[.5:.95], AP50, AP75, AR@[.5:.95]) with pycocotools, built in memory.

Category ids are object ids; boxes are x0, y0, x1, y1 pixels on input and COCO's x, y, w, h inside.
pycocotools prints progress; it is silenced here.
"""

from __future__ import annotations

import contextlib
import io

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

METRIC_NAMES = ("AP", "AP50", "AP75", "AR")


def _xywh(box: np.ndarray) -> list[float]:
    x0, y0, x1, y1 = (float(v) for v in box)
    return [x0, y0, max(x1 - x0, 0.0), max(y1 - y0, 0.0)]


class CocoAccumulator:
    """Collects frames of ground-truth and detected boxes; `compute()` runs COCOeval (bbox)."""

    def __init__(self) -> None:
        self._images: list[dict] = []
        self._gts: list[dict] = []
        self._dets: list[dict] = []
        self._categories: set[int] = set()

    def add_frame(self, width: int, height: int, gt_ids: list[int], gt_boxes: np.ndarray,
                  det_ids: list[int], det_boxes: np.ndarray, det_scores: list[float]) -> None:
        """Add one image: gt_boxes (G, 4) and det_boxes (D, 4) as x0, y0, x1, y1 pixels."""
        image_id = len(self._images) + 1
        self._images.append({"id": image_id, "width": int(width), "height": int(height)})
        for obj_id, box in zip(gt_ids, np.asarray(gt_boxes).reshape(-1, 4), strict=True):
            xywh = _xywh(box)
            self._gts.append({"id": len(self._gts) + 1, "image_id": image_id, "category_id": int(obj_id),
                              "bbox": xywh, "area": xywh[2] * xywh[3], "iscrowd": 0})
            self._categories.add(int(obj_id))
        for obj_id, box, score in zip(det_ids, np.asarray(det_boxes).reshape(-1, 4), det_scores, strict=True):
            self._dets.append({"image_id": image_id, "category_id": int(obj_id), "bbox": _xywh(box),
                               "score": float(score)})
            self._categories.add(int(obj_id))

    def compute(self) -> dict[str, float | None]:
        """AP, AP50, AP75 and AR (100 detections per image, all areas); None without ground truth."""
        if not self._gts:
            return dict.fromkeys(METRIC_NAMES)
        if not self._dets:
            return dict.fromkeys(METRIC_NAMES, 0.0)
        with contextlib.redirect_stdout(io.StringIO()):
            gt = COCO()
            gt.dataset = {"images": self._images, "annotations": self._gts,
                          "categories": [{"id": c, "name": str(c)} for c in sorted(self._categories)]}
            gt.createIndex()
            dt = gt.loadRes([dict(d) for d in self._dets])
            coco_eval = COCOeval(gt, dt, "bbox")
            coco_eval.evaluate()
            coco_eval.accumulate()
            coco_eval.summarize()
        stats = coco_eval.stats
        values = (stats[0], stats[1], stats[2], stats[8])
        return {name: (float(v) if v >= 0 else None) for name, v in zip(METRIC_NAMES, values, strict=True)}
