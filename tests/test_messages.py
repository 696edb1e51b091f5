"""Detections -> ROS messages: copied headers, poses, vision_msgs fields, markers, overlay, diagnostics."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

pytest.importorskip("vision_msgs.msg")

from scipy.spatial.transform import Rotation
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from motpose_core.catalog import load_catalog
from motpose_core.geometry import box_corners, project, transform
from motpose_ros.runtime import messages, overlay

CATALOG = load_catalog()
K = np.array([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])


@dataclass
class Det:
    """The fields of the model's Detection that the messages use."""

    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    box_xyxy: np.ndarray = field(default_factory=lambda: np.array([10.0, 20.0, 50.0, 80.0]))


def _header() -> Header:
    h = Header(frame_id="camera_optical")
    h.stamp.sec, h.stamp.nanosec = 1700000000, 123456789
    return h


def _dets() -> list[Det]:
    R1 = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    return [Det(2, 0.9, R1, np.array([0.05, -0.02, 0.6]), np.array([100.0, 50.0, 180.0, 150.0])),
            Det(5, 0.4, np.eye(3), np.array([-0.1, 0.05, 0.8]))]


def _assert_header(h, ref):
    assert h.frame_id == ref.frame_id
    assert (h.stamp.sec, h.stamp.nanosec) == (ref.stamp.sec, ref.stamp.nanosec)
    assert h is not ref


def test_pose_msg_matches_rotation():
    det = _dets()[0]
    p = messages.pose_msg(det.R, det.t)
    q = [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), det.R, atol=1e-9)
    assert (p.position.x, p.position.y, p.position.z) == pytest.approx(tuple(det.t))


@pytest.mark.parametrize("seed", range(3))
def test_quaternions_match_scipy(seed):
    rots = Rotation.random(200, random_state=seed)
    # include the cases of each branch: identity and half turns about each axis
    special = Rotation.from_rotvec(np.array([[0, 0, 0], [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi],
                                             [np.pi / np.sqrt(2), np.pi / np.sqrt(2), 0]]))
    R = np.concatenate([rots.as_matrix(), special.as_matrix()])
    q = messages.quaternions(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-9)


def test_shared_poses_give_the_same_messages():
    header, dets = _header(), _dets()
    poses = messages.poses(dets)
    assert messages.detection3d_array(dets, [1, 2], header, CATALOG, poses) == \
        messages.detection3d_array(dets, [1, 2], header, CATALOG)
    assert messages.poses([]) == []


def test_template_built_messages_serialise_like_constructed_ones():
    """The builders copy default messages (messages._new): the bytes on the wire are those of messages
    built field by field, no list is shared between two messages, and the defaults stay defaults."""
    from geometry_msgs.msg import PoseWithCovariance, Vector3
    from rclpy.serialization import serialize_message
    from vision_msgs.msg import (
        BoundingBox3D,
        Detection3D,
        Detection3DArray,
        ObjectHypothesis,
        ObjectHypothesisWithPose,
    )

    header, dets = _header(), _dets()
    out = messages.detection3d_array(dets, [1, 2], header, CATALOG)
    poses = messages.poses(dets)
    expected = Detection3DArray(header=messages.copy_header(header), detections=[
        Detection3D(header=messages.copy_header(header), id=str(tid), results=[ObjectHypothesisWithPose(
            hypothesis=ObjectHypothesis(class_id=CATALOG[d.obj_id].name, score=d.score),
            pose=PoseWithCovariance(pose=pose))],
            bbox=BoundingBox3D(center=pose, size=Vector3(x=float(CATALOG[d.obj_id].size_m[0]),
                                                         y=float(CATALOG[d.obj_id].size_m[1]),
                                                         z=float(CATALOG[d.obj_id].size_m[2]))))
        for d, tid, pose in zip(dets, [1, 2], poses, strict=True)])
    assert serialize_message(out) == serialize_message(expected)
    assert out.detections[0].results is not out.detections[1].results
    again = messages.detection3d_array(dets, [1, 2], header, CATALOG)
    assert again.detections is not out.detections
    messages.marker_array(dets, [1, 2], header, CATALOG, [3])
    for cls, template in messages._TEMPLATES.items():
        assert template == cls(), cls.__name__


def test_pose_array():
    header = _header()
    out = messages.pose_array(_dets(), header)
    _assert_header(out.header, header)
    assert len(out.poses) == 2 and out.poses[1].position.z == pytest.approx(0.8)


def test_detection3d_array_fields():
    header, dets = _header(), _dets()
    out = messages.detection3d_array(dets, [7, 12], header, CATALOG)
    _assert_header(out.header, header)
    assert [d.id for d in out.detections] == ["7", "12"]
    for msg, det in zip(out.detections, dets, strict=True):
        _assert_header(msg.header, header)
        [hyp] = msg.results
        assert hyp.hypothesis.class_id == CATALOG[det.obj_id].name
        assert hyp.hypothesis.score == pytest.approx(det.score)
        assert hyp.pose.pose == msg.bbox.center
        size = CATALOG[det.obj_id].size_m
        assert (msg.bbox.size.x, msg.bbox.size.y, msg.bbox.size.z) == pytest.approx(tuple(size))
        assert msg.bbox.center.position.z == pytest.approx(det.t[2])


def test_detection2d_array_box():
    header = _header()
    out = messages.detection2d_array(_dets(), [1, 2], header, CATALOG)
    d = out.detections[0]
    _assert_header(d.header, header)
    assert (d.bbox.center.position.x, d.bbox.center.position.y) == (140.0, 100.0)
    assert (d.bbox.size_x, d.bbox.size_y) == (80.0, 100.0)
    assert d.results[0].hypothesis.class_id == CATALOG[2].name and d.id == "1"
    assert d.results[0].pose.pose.position.z == pytest.approx(0.6)


def test_empty_arrays_keep_the_header():
    header = _header()
    for out in (messages.detection3d_array([], [], header, CATALOG),
                messages.detection2d_array([], [], header, CATALOG), messages.pose_array([], header)):
        _assert_header(out.header, header)
    assert messages.detection3d_array([], [], header, CATALOG).detections == []


def test_markers_add_and_delete_vanished():
    header = _header()
    out = messages.marker_array(_dets(), [3, 4], header, CATALOG, vanished_ids=[1])
    deletes = [m for m in out.markers if m.action == Marker.DELETE]
    assert sorted((m.ns, m.id) for m in deletes) == [("boxes", 1), ("labels", 1)]
    adds = [m for m in out.markers if m.action == Marker.ADD]
    assert sorted((m.ns, m.id) for m in adds) == [("boxes", 3), ("boxes", 4), ("labels", 3), ("labels", 4)]
    cube = next(m for m in adds if m.ns == "boxes" and m.id == 3)
    assert cube.type == Marker.CUBE and cube.scale.x == pytest.approx(CATALOG[2].size_m[0])
    text = next(m for m in adds if m.ns == "labels" and m.id == 3)
    assert CATALOG[2].name in text.text and "#3" in text.text
    for m in out.markers:
        _assert_header(m.header, header)
    [clear] = messages.delete_all_markers(header).markers
    assert clear.action == Marker.DELETEALL


def test_label_info():
    info = messages.label_info(CATALOG, _header(), 0.3)
    assert [c.class_id for c in info.class_map] == CATALOG.ids
    assert [c.class_name for c in info.class_map] == CATALOG.names
    assert info.threshold == pytest.approx(0.3)


def test_draw_detections_draws_the_projected_box():
    image = np.zeros((240, 320, 3), np.uint8)
    det = Det(2, 0.9, np.eye(3), np.array([0.0, 0.0, 0.6]))
    out = overlay.draw_detections(image, [det], K, CATALOG, [1])
    assert image.max() == 0  # input untouched
    px = project(transform(box_corners(CATALOG[2].size_m), det.R, det.t), K)
    for u, v in np.round(px).astype(int):
        assert out[v - 2:v + 3, u - 2:u + 3].max() > 0  # every corner has ink
    assert out[120, 160].max() == 0  # the box centre is not filled
    behind = Det(2, 0.9, np.eye(3), np.array([0.0, 0.0, -0.5]))
    assert overlay.draw_detections(image, [behind], K, CATALOG, [1]).max() == 0


def test_diagnostics():
    stamp = _header().stamp
    out = messages.diagnostics(stamp, "motpose_node: inference", 1, "dropping frames",
                               {"rate_hz": 9.87654, "dropped_frames": 3})
    [status] = out.status
    assert status.level == b"\x01" and status.message == "dropping frames"
    assert {kv.key: kv.value for kv in status.values} == {"rate_hz": "9.877", "dropped_frames": "3"}
    assert out.header.stamp.sec == stamp.sec
