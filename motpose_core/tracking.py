"""A small multi-object tracker that gives detections ids stable across frames (numpy + scipy).

Between consecutive frames, detections are matched to the live tracks of the same class by a
Hungarian assignment (`scipy.optimize.linear_sum_assignment`) on a cost mixing the 3-D centre
distance (relative to a gate in metres) and the 2-D box IoU. A pair is allowed only when the
centres are within the gate or the boxes overlap by at least `min_iou`. Unmatched detections start
new tracks with fresh ids; a track not matched for more than `max_missed` frames is retired.
`reset()` forgets all tracks (the node calls it whenever the temporal buffer is reset); ids keep
increasing across resets so that an id never names two different instances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

_FORBIDDEN = 1e6


@dataclass
class Track:
    """One tracked instance: its id, class and last observed state."""

    track_id: int
    obj_id: int
    center: np.ndarray  # (3,) metres, camera frame
    box: np.ndarray  # (4,) x1, y1, x2, y2 pixels
    missed: int = 0
    age: int = 1


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) IoU of xyxy boxes a (n, 4) and b (m, 4)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])  # (n, m, 2)
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0.0, None).prod(axis=2)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0.0, None).prod(axis=1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0.0, None).prod(axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


class Tracker:
    """Assigns track ids to per-frame detections of (class id, 3-D centre, 2-D box)."""

    def __init__(self, max_missed: int = 5, gate_m: float = 0.1, min_iou: float = 0.1,
                 distance_weight: float = 0.5) -> None:
        if max_missed < 0:
            raise ValueError(f"max_missed must be >= 0, got {max_missed}")
        if not gate_m > 0:
            raise ValueError(f"gate_m must be positive, got {gate_m}")
        if not 0.0 <= min_iou <= 1.0 or not 0.0 <= distance_weight <= 1.0:
            raise ValueError("min_iou and distance_weight must be in [0, 1]")
        self.max_missed = int(max_missed)
        self.gate_m = float(gate_m)
        self.min_iou = float(min_iou)
        self.distance_weight = float(distance_weight)
        self.tracks: list[Track] = []
        self._next_id = 1

    def reset(self) -> None:
        """Forget every track (ids are not reused)."""
        self.tracks = []

    @property
    def live_ids(self) -> list[int]:
        return [t.track_id for t in self.tracks]

    def _cost(self, obj_ids: np.ndarray, centers: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """(n_det, n_track) cost, _FORBIDDEN where class differs or the pair is outside the gate."""
        t_ids = np.array([t.obj_id for t in self.tracks])
        t_centers = np.stack([t.center for t in self.tracks])  # (m, 3)
        t_boxes = np.stack([t.box for t in self.tracks])  # (m, 4)
        dist = np.linalg.norm(centers[:, None, :] - t_centers[None, :, :], axis=2)  # (n, m)
        iou = box_iou(boxes, t_boxes)  # (n, m)
        w = self.distance_weight
        cost = w * np.minimum(dist / self.gate_m, 2.0) + (1.0 - w) * (1.0 - iou)
        allowed = (obj_ids[:, None] == t_ids[None, :]) & ((dist <= self.gate_m) | (iou >= self.min_iou))
        return np.where(allowed, cost, _FORBIDDEN)

    def update(self, obj_ids, centers, boxes) -> list[int]:
        """Track ids (one per detection, in input order) for this frame's detections.

        obj_ids (n,) class ids, centers (n, 3) metres, boxes (n, 4) xyxy pixels.
        """
        obj_ids = np.asarray(obj_ids, dtype=np.int64).reshape(-1)
        n = obj_ids.size
        centers = np.asarray(centers, dtype=np.float64).reshape(n, 3)
        boxes = np.asarray(boxes, dtype=np.float64).reshape(n, 4)
        assigned: list[int | None] = [None] * n
        matched_tracks: set[int] = set()
        if n and self.tracks:
            cost = self._cost(obj_ids, centers, boxes)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] >= _FORBIDDEN:
                    continue
                track = self.tracks[c]
                track.center, track.box = centers[r].copy(), boxes[r].copy()
                track.missed, track.age = 0, track.age + 1
                assigned[r] = track.track_id
                matched_tracks.add(c)
        survivors = []
        for k, track in enumerate(self.tracks):
            if k not in matched_tracks:
                track.missed += 1
            if track.missed <= self.max_missed:
                survivors.append(track)
        self.tracks = survivors
        for r in range(n):
            if assigned[r] is None:
                track = Track(self._next_id, int(obj_ids[r]), centers[r].copy(), boxes[r].copy())
                self._next_id += 1
                self.tracks.append(track)
                assigned[r] = track.track_id
        return [int(a) for a in assigned]  # type: ignore[arg-type]
