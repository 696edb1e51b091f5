"""Model detections <-> ROS messages: PoseArray, vision_msgs Detection3D/2D arrays, RViz markers,
tf2 transforms (TFMessage), LabelInfo and the diagnostics status; and back, a Detection3DArray's
poses (`detections_from_msg`) for replay's evaluation and the demo's overlay.

Every output header is the source image's header (stamp and frame_id copied, never now()). A
detection is anything with `obj_id, score, R (3, 3), t (3,), box_xyxy (4,)` (the model's
`Detection`); `track_ids` are the tracker's ids for the same list, published as `Detection*.id`.
The builders take the frame's `poses` (from `poses(detections)`, computed once per frame) so that
the node converts each rotation only once; message construction is most of the node's overhead.
Composite messages are shallow copies of a default one with every field of the frame set anew
(`_new`); the untouched defaults (zero covariances, empty strings) are shared between messages, so
the messages built here are read-only: `copy.deepcopy` one before changing it in place.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (
    Point,
    Pose,
    PoseArray,
    PoseWithCovariance,
    Quaternion,
    Transform,
    TransformStamped,
    Vector3,
)
from scipy.spatial.transform import Rotation
from std_msgs.msg import ColorRGBA, Header
from vision_msgs.msg import (
    BoundingBox2D,
    BoundingBox3D,
    Detection2D,
    Detection2DArray,
    Detection3D,
    Detection3DArray,
    LabelInfo,
    ObjectHypothesis,
    ObjectHypothesisWithPose,
    Point2D,
    Pose2D,
    VisionClass,
)
from visualization_msgs.msg import Marker, MarkerArray

from motpose_core.catalog import ObjectCatalog

MARKER_NAMESPACES = ("boxes", "labels")


_TEMPLATES: dict[type, Any] = {}


def _new(cls: type, **fields: Any) -> Any:
    """A `cls` message with `fields` set, from a shallow copy of a default one: `cls(**fields)` would
    also build every default sub-message it then replaces (Detection3D(): ~5x the cost). The
    fields set must be new objects; the untouched defaults are shared and never modified."""
    template = _TEMPLATES.get(cls)
    if template is None:
        template = _TEMPLATES[cls] = cls()
    msg = copy.copy(template)
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


def copy_header(header: Header) -> Header:
    """A new Header with the same stamp and frame_id (messages must not share one object)."""
    out = Header(frame_id=header.frame_id)
    out.stamp.sec, out.stamp.nanosec = header.stamp.sec, header.stamp.nanosec
    return out


def quaternions(R: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation matrices -> (n, 4) unit quaternions x, y, z, w with w >= 0 (batched)."""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)).as_quat(canonical=True)


def pose_msg(R: np.ndarray, t: np.ndarray, quat: np.ndarray | None = None) -> Pose:
    """geometry_msgs/Pose of the object in the camera frame (x_cam = R x_model + t)."""
    x, y, z, w = (float(v) for v in (quaternions(R)[0] if quat is None else quat))
    tx, ty, tz = (float(v) for v in np.asarray(t, dtype=np.float64).reshape(3))
    return _new(Pose, position=Point(x=tx, y=ty, z=tz), orientation=Quaternion(x=x, y=y, z=z, w=w))


def poses(detections: Sequence[Any]) -> list[Pose]:
    """The Pose of every detection (rotations converted in one batch)."""
    if not detections:
        return []
    quats = quaternions(np.stack([d.R for d in detections]))
    return [pose_msg(d.R, d.t, q) for d, q in zip(detections, quats, strict=True)]


def _poses_or(detections: Sequence[Any], frame_poses: Sequence[Pose] | None) -> Sequence[Pose]:
    return poses(detections) if frame_poses is None else frame_poses


def pose_array(detections: Sequence[Any], header: Header,
               frame_poses: Sequence[Pose] | None = None) -> PoseArray:
    return _new(PoseArray, header=copy_header(header), poses=list(_poses_or(detections, frame_poses)))


def _hypothesis(det: Any, catalog: ObjectCatalog, pose: Pose) -> ObjectHypothesisWithPose:
    """Class (object name), score and pose; covariance left zero (unknown)."""
    return _new(ObjectHypothesisWithPose,
                hypothesis=ObjectHypothesis(class_id=catalog[int(det.obj_id)].name, score=float(det.score)),
                pose=_new(PoseWithCovariance, pose=pose))


def detection3d_array(detections: Sequence[Any], track_ids: Sequence[int], header: Header,
                      catalog: ObjectCatalog, frame_poses: Sequence[Pose] | None = None) -> Detection3DArray:
    """class_id = object name, bbox = the object's box (catalogue size, metres) at its pose."""
    out = []
    for det, tid, pose in zip(detections, track_ids, _poses_or(detections, frame_poses), strict=True):
        sx, sy, sz = (float(v) for v in catalog[int(det.obj_id)].size_m)
        out.append(_new(Detection3D, header=copy_header(header), results=[_hypothesis(det, catalog, pose)],
                        bbox=_new(BoundingBox3D, center=pose, size=Vector3(x=sx, y=sy, z=sz)), id=str(tid)))
    return _new(Detection3DArray, header=copy_header(header), detections=out)


def detection2d_array(detections: Sequence[Any], track_ids: Sequence[int], header: Header,
                      catalog: ObjectCatalog, frame_poses: Sequence[Pose] | None = None) -> Detection2DArray:
    """bbox = the predicted image box (pixels); the hypothesis also carries the 6-D pose."""
    out = []
    for det, tid, pose in zip(detections, track_ids, _poses_or(detections, frame_poses), strict=True):
        x1, y1, x2, y2 = (float(v) for v in np.asarray(det.box_xyxy).reshape(4))
        center = _new(Pose2D, position=Point2D(x=(x1 + x2) / 2.0, y=(y1 + y2) / 2.0), theta=0.0)
        bbox = _new(BoundingBox2D, center=center, size_x=x2 - x1, size_y=y2 - y1)
        out.append(_new(Detection2D, header=copy_header(header), results=[_hypothesis(det, catalog, pose)],
                        bbox=bbox, id=str(tid)))
    return _new(Detection2DArray, header=copy_header(header), detections=out)


@dataclass(frozen=True)
class PoseDetection:
    """One object's pose in the camera frame (x_cam = R x_model + t, metres) with its score."""

    obj_id: int
    score: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    track_id: int | None = None


def detection_from_msg(det: Any, catalog: ObjectCatalog) -> PoseDetection | None:
    """A vision_msgs Detection3D (rclpy or rosbags message) -> its first hypothesis's pose and score
    with the track id of `det.id` (None when not a number); None without hypotheses."""
    if not det.results:
        return None
    hyp = det.results[0]
    pose = hyp.pose.pose
    q = pose.orientation
    R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    t = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=np.float64)
    track = str(det.id).strip()
    return PoseDetection(catalog.resolve(hyp.hypothesis.class_id), float(hyp.hypothesis.score), R, t,
                         int(track) if track.lstrip("-").isdigit() else None)


def detections_from_msg(msg: Any, catalog: ObjectCatalog) -> list[PoseDetection]:
    """A vision_msgs Detection3DArray (rclpy or rosbags message) -> its detections (first hypothesis)."""
    decoded = (detection_from_msg(det, catalog) for det in msg.detections)
    return [d for d in decoded if d is not None]


def tf_frame(catalog: ObjectCatalog, obj_id: int, track_id: int) -> str:
    """The tf2 child frame of a detection: `<class>_<track id>`, e.g. `003_cracker_box_4`."""
    return f"{catalog[int(obj_id)].name}_{int(track_id)}"


def tf_message(detections: Sequence[Any], track_ids: Sequence[int], header: Header, catalog: ObjectCatalog,
               frame_poses: Sequence[Pose] | None = None):
    """tf2_msgs/TFMessage: each detection as the transform from the image's frame (header.frame_id, at
    its stamp) to its `tf_frame`, i.e. the object's pose in the camera optical frame."""
    from tf2_msgs.msg import TFMessage

    out = []
    for det, tid, pose in zip(detections, track_ids, _poses_or(detections, frame_poses), strict=True):
        p, q = pose.position, pose.orientation
        transform = Transform(translation=Vector3(x=p.x, y=p.y, z=p.z),
                              rotation=Quaternion(x=q.x, y=q.y, z=q.z, w=q.w))
        child = tf_frame(catalog, det.obj_id, tid)
        out.append(TransformStamped(header=copy_header(header), child_frame_id=child, transform=transform))
    return TFMessage(transforms=out)


def _color(catalog: ObjectCatalog, obj_id: int, alpha: float) -> ColorRGBA:
    r, g, b = catalog[int(obj_id)].proxy_color
    return ColorRGBA(r=r / 255.0, g=g / 255.0, b=b / 255.0, a=alpha)


def _marker(header: Header, ns: str, marker_id: int, action: int, **fields: Any) -> Marker:
    return _new(Marker, header=copy_header(header), ns=ns, id=int(marker_id), action=action, **fields)


def marker_array(detections: Sequence[Any], track_ids: Sequence[int], header: Header, catalog: ObjectCatalog,
                 vanished_ids: Sequence[int] = (), frame_poses: Sequence[Pose] | None = None) -> MarkerArray:
    """A box (CUBE) and a label (TEXT) per detection, marker id = track id; DELETE for `vanished_ids`."""
    out = MarkerArray()
    for tid in vanished_ids:
        for ns in MARKER_NAMESPACES:
            out.markers.append(_marker(header, ns, tid, Marker.DELETE))
    for det, tid, pose in zip(detections, track_ids, _poses_or(detections, frame_poses), strict=True):
        info = catalog[int(det.obj_id)]
        sx, sy, sz = (float(v) for v in info.size_m)
        out.markers.append(_marker(header, "boxes", tid, Marker.ADD, type=Marker.CUBE, pose=pose,
                                   scale=Vector3(x=sx, y=sy, z=sz), color=_color(catalog, det.obj_id, 0.5)))
        label = _new(Pose, position=Point(x=pose.position.x, y=pose.position.y - 0.6 * info.diameter_m,
                                          z=pose.position.z), orientation=Quaternion(w=1.0))
        out.markers.append(_marker(header, "labels", tid, Marker.ADD, type=Marker.TEXT_VIEW_FACING,
                                   pose=label, scale=Vector3(z=0.02), color=_color(catalog, det.obj_id, 1.0),
                                   text=f"{info.name} #{tid} {float(det.score):.2f}"))
    return out


def delete_all_markers(header: Header) -> MarkerArray:
    """Clears every marker of this publisher (sent on reset and deactivate)."""
    return MarkerArray(markers=[_marker(header, "", 0, Marker.DELETEALL)])


def label_info(catalog: ObjectCatalog, header: Header, threshold: float) -> LabelInfo:
    """The class map (object id -> name) of the catalogue and the score threshold."""
    classes = [VisionClass(class_id=o.obj_id, class_name=o.name) for o in catalog.objects]
    return LabelInfo(header=copy_header(header), class_map=classes, threshold=float(threshold))


def diagnostics(header_stamp, name: str, level: int | bytes, message: str,
                values: dict[str, Any]) -> DiagnosticArray:
    """One DiagnosticStatus (name, level OK/WARN/ERROR as int or DiagnosticStatus constant, message,
    key/values) at `header_stamp`."""
    level_byte = level if isinstance(level, bytes) else bytes([int(level)])
    status = DiagnosticStatus(level=level_byte, name=name, message=message, hardware_id="motpose",
                              values=[KeyValue(key=str(k), value=_format(v)) for k, v in values.items()])
    out = DiagnosticArray(status=[status])
    out.header.stamp = header_stamp
    return out


def _format(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)
