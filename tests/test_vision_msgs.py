"""vision_msgs over DDS: a Detection3DArray, a Detection2DArray and a latched LabelInfo go from one
node to another with every field intact (our build of vision_msgs 4.1.1 must be wire-identical)."""

from __future__ import annotations

import pytest

pytest.importorskip("rclpy")
vision_msgs = pytest.importorskip("vision_msgs.msg")

from geometry_msgs.msg import Point, Pose, PoseWithCovariance, Quaternion, Vector3  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from ros_helpers import Collector, message_to_dict, ros_client_fixture, stamp_msg  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

pytestmark = pytest.mark.ros

TIMEOUT = 15.0


def _header(seconds: float, frame_id: str = "camera_color_optical_frame") -> Header:
    return Header(stamp=stamp_msg(seconds), frame_id=frame_id)


def _pose(k: int) -> Pose:
    return Pose(position=Point(x=0.1 * k, y=-0.25 + k, z=0.75 + 0.5 * k),
                orientation=Quaternion(x=0.5, y=-0.5, z=0.5, w=0.5 if k % 2 else -0.5))


def _hypothesis(k: int, name: str, score: float):
    cov = [float(i) * 0.001 + k for i in range(36)]
    return vision_msgs.ObjectHypothesisWithPose(
        hypothesis=vision_msgs.ObjectHypothesis(class_id=name, score=score),
        pose=PoseWithCovariance(pose=_pose(k), covariance=cov))


def _detection3d_array() -> vision_msgs.Detection3DArray:
    header = _header(1234.000056789)
    dets = []
    for k, (name, track) in enumerate([("002_master_chef_can", "7"), ("005_tomato_soup_can", "12")]):
        dets.append(vision_msgs.Detection3D(
            header=header,
            results=[_hypothesis(k, name, 0.875 - 0.25 * k), _hypothesis(k + 3, "other", 0.0625)],
            bbox=vision_msgs.BoundingBox3D(center=_pose(k), size=Vector3(x=0.102, y=0.103, z=0.14 + k)),
            id=track))
    return vision_msgs.Detection3DArray(header=header, detections=dets)


def _detection2d_array() -> vision_msgs.Detection2DArray:
    header = _header(99.5, "cam")
    det = vision_msgs.Detection2D(
        header=header, results=[_hypothesis(2, "021_bleach_cleanser", 0.5)],
        bbox=vision_msgs.BoundingBox2D(
            center=vision_msgs.Pose2D(position=vision_msgs.Point2D(x=320.25, y=240.75), theta=0.125),
            size_x=64.5, size_y=32.25),
        id="3")
    return vision_msgs.Detection2DArray(header=header, detections=[det])


def _label_info() -> vision_msgs.LabelInfo:
    classes = [vision_msgs.VisionClass(class_id=i, class_name=f"{i:03d}_object") for i in (1, 2, 21, 65535)]
    return vision_msgs.LabelInfo(header=_header(5.0, "cam"), class_map=classes, threshold=0.25)


ros = ros_client_fixture("vision_msgs_receiver", scope="function")


def test_detection_arrays_cross_dds_intact(ros):
    sender = ros.create_node("vision_msgs_sender")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub3 = sender.create_publisher(vision_msgs.Detection3DArray, "detections", qos)
    pub2 = sender.create_publisher(vision_msgs.Detection2DArray, "detections_2d", qos)
    got3 = Collector(ros.node, vision_msgs.Detection3DArray, "detections", qos)
    got2 = Collector(ros.node, vision_msgs.Detection2DArray, "detections_2d", qos)
    assert got3.wait_for_publisher(TIMEOUT) and got2.wait_for_publisher(TIMEOUT)

    sent3, sent2 = _detection3d_array(), _detection2d_array()
    pub3.publish(sent3)
    pub2.publish(sent2)
    assert got3.wait_for_count(1, TIMEOUT) and got2.wait_for_count(1, TIMEOUT)

    recv3, recv2 = got3.messages[0], got2.messages[0]
    assert message_to_dict(recv3) == message_to_dict(sent3)
    assert message_to_dict(recv2) == message_to_dict(sent2)
    assert recv3 == sent3 and recv2 == sent2
    assert recv3.detections[1].id == "12"
    assert recv3.detections[0].results[0].hypothesis.class_id == "002_master_chef_can"
    assert recv3.header.stamp == sent3.header.stamp and recv3.header.frame_id == "camera_color_optical_frame"


def test_label_info_is_latched(ros):
    sender = ros.create_node("label_info_sender")
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = sender.create_publisher(vision_msgs.LabelInfo, "label_info", latched)
    sent = _label_info()
    pub.publish(sent)  # before anyone subscribes: a late joiner must still get it

    got = Collector(ros.node, vision_msgs.LabelInfo, "label_info", latched)
    assert got.wait_for_count(1, TIMEOUT)
    recv = got.messages[0]
    assert message_to_dict(recv) == message_to_dict(sent)
    assert [c.class_id for c in recv.class_map] == [1, 2, 21, 65535]
    assert recv.threshold == pytest.approx(0.25)
