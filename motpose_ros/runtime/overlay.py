"""Overlay drawing: detections' poses drawn over the camera image, for the node's debug image and
for recorded results (`motpose demo`).

Each object is the 12 projected edges of its catalogue box in its `proxy_color`, with a name /
track / score label, as the paper's Figure 3; `caption` adds a banner. Recorded
`/motpose/detections` messages are decoded back into detections by
`motpose_ros.runtime.messages.detections_from_msg`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from motpose_core.catalog import ObjectCatalog
from motpose_core.geometry import BOX_EDGES, box_corners, project, transform


def draw_detections(image_rgb: np.ndarray, detections: Sequence[Any], K: np.ndarray, catalog: ObjectCatalog,
                    track_ids: Sequence[int] | None = None) -> np.ndarray:
    """A copy of the (H, W, 3) uint8 RGB image with each detection's 3-D box (12 projected edges)
    and label drawn.

    A detection is anything with `obj_id, score, R, t`; its label shows `track_ids[i]` when given,
    else its `track_id` when it has one, else its position in the list.
    """
    if track_ids is None:
        track_ids = [d.track_id if getattr(d, "track_id", None) is not None else i
                     for i, d in enumerate(detections)]
    K = np.asarray(K, dtype=np.float64)
    out = np.ascontiguousarray(image_rgb).copy()
    for det, tid in zip(detections, track_ids, strict=True):
        info = catalog[int(det.obj_id)]
        corners = transform(box_corners(info.size_m), det.R, det.t)  # (8, 3) camera frame
        color = tuple(int(c) for c in info.proxy_color)
        if np.any(corners[:, 2] <= 1e-6):
            continue  # behind or at the camera: no valid projection
        px = project(corners, K)
        if not np.all(np.isfinite(px)) or np.abs(px).max() > 1e5:
            continue
        pts = np.round(px).astype(np.int32)
        for a, b in BOX_EDGES:
            cv2.line(out, (int(pts[a, 0]), int(pts[a, 1])), (int(pts[b, 0]), int(pts[b, 1])), color, 2,
                     cv2.LINE_AA)
        x, y = int(pts[:, 0].min()), int(pts[:, 1].min())
        cv2.putText(out, f"{info.name} #{tid} {float(det.score):.2f}", (x, max(y - 4, 10)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1, cv2.LINE_AA)
    return out


def caption(image_rgb: np.ndarray, text: str) -> np.ndarray:
    """The image with `text` in white on a dark banner across its top-left corner (in place)."""
    scale = max(image_rgb.shape[1] / 640.0, 0.4) * 0.5
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(image_rgb, (0, 0), (w + 8, h + base + 8), (0, 0, 0), -1)
    cv2.putText(image_rgb, text, (4, h + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return image_rgb
