"""The prediction record evaluation works on: one detected object instance in one frame.

The model's `Detection` (motpose_core.model.postprocess) has the same fields, and the evaluator
accepts it directly (duck typing), so this module does not import the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Prediction:
    """One predicted instance: object id, score, pose (metres), optional box, inference time (s)."""

    obj_id: int
    score: float
    R: np.ndarray  # (3, 3) model -> camera rotation
    t: np.ndarray  # (3,) model -> camera translation, metres
    box_xyxy: np.ndarray | None = None  # (4,) pixels in the frame's image size, or None
    time: float = -1.0  # seconds spent on the image (BOP `time`), -1 when unknown

    @classmethod
    def from_detection(cls, det: object, box_scale: tuple[float, float] = (1.0, 1.0),
                       time: float = -1.0) -> Prediction:
        """Copy a model `Detection`; `box_scale` (sx, sy) maps its box to the frame's pixel size."""
        box = getattr(det, "box_xyxy", None)
        if box is not None:
            sx, sy = box_scale
            box = np.asarray(box, dtype=np.float64) * np.array([sx, sy, sx, sy])
        return cls(int(det.obj_id), float(det.score), np.asarray(det.R, dtype=np.float64).reshape(3, 3),
                   np.asarray(det.t, dtype=np.float64).reshape(3), box, float(time))
