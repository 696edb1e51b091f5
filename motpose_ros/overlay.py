"""Overlay drawing for recorded results: poses from a Detection3DArray drawn over the camera image.

The drawing itself is the node's debug overlay (`motpose_ros.messages.draw_detections`: the 12
projected edges of each object's catalogue box in its `proxy_color`, with a name / track / score
label, as the paper's Figure 3); this module turns recorded `/motpose/detections` messages back into
detections for it and adds a caption banner.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from motpose_core.catalog import ObjectCatalog
from motpose_ros import messages


@dataclass(frozen=True)
class PoseDetection:
    """One object's pose in the camera frame (x_cam = R x_model + t, metres) with its score."""

    obj_id: int
    score: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    track_id: int | None = None


def detections_from_msg(msg: Any, catalog: ObjectCatalog) -> list[PoseDetection]:
    """A vision_msgs Detection3DArray (rclpy or rosbags message) -> its detections (first hypothesis)."""
    out = []
    for det in msg.detections:
        if not det.results:
            continue
        hyp = det.results[0]
        pose = hyp.pose.pose
        q = pose.orientation
        R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        t = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=np.float64)
        track = str(det.id).strip()
        out.append(PoseDetection(catalog.resolve(hyp.hypothesis.class_id), float(hyp.hypothesis.score), R, t,
                                 int(track) if track.lstrip("-").isdigit() else None))
    return out


def draw_detections(image_rgb: np.ndarray, detections: Sequence[Any], K: np.ndarray,
                    catalog: ObjectCatalog) -> np.ndarray:
    """A copy of the (H, W, 3) uint8 RGB image with each detection's projected 3-D box and label.

    A detection is anything with `obj_id, score, R, t`; its label shows `track_id` when it has one,
    else its position in the list.
    """
    ids = [d.track_id if getattr(d, "track_id", None) is not None else i for i, d in enumerate(detections)]
    return messages.draw_detections(image_rgb, detections, ids, np.asarray(K, dtype=np.float64), catalog)


def caption(image_rgb: np.ndarray, text: str) -> np.ndarray:
    """The image with `text` in white on a dark banner across its top-left corner (in place)."""
    scale = max(image_rgb.shape[1] / 640.0, 0.4) * 0.5
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(image_rgb, (0, 0), (w + 8, h + base + 8), (0, 0, 0), -1)
    cv2.putText(image_rgb, text, (4, h + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return image_rgb
