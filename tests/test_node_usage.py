"""motpose_node as a ROS user meets it (issue 25), over real DDS: the node runs as its own process
(`python -m motpose_ros.runtime.node --ros-args ...`) and this test process is the outside publisher,
service client and subscriber.

- refused lifecycle transitions answer success=false and the node keeps running;
- `lossless: true` alone is lossless (the input QoS follows), contradictions are refused;
- frames lost before the node are estimated from the stamps and raise /diagnostics to WARN, as do
  rejected frames; a lost frame does not reset the temporal buffer, a long gap does;
- a raw 640x480 stream from a driver with the default (reliable) QoS arrives with the default
  parameters and Fast DDS's default transports;
- a camera_info of another size warns once, `known_objects` refuses a plain string;
- `publish_tf` puts every detection on /tf under the image's frame;
- `motpose replay --through-node` runs the node on the environment's ROS_DOMAIN_ID.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("vision_msgs.msg")
pytest.importorskip("tf2_msgs.msg")
pytest.importorskip("torch")

from ros_helpers import (
    REPO,
    TINY_K,
    Collector,
    NodeHarness,
    NodeProcess,
    RosTestContext,
    call_service,
    camera_info_msg,
    change_state,
    foreign_bag,
    image_msg,
    lifecycle_state,
    ros_client_fixture,
    set_parameters,
    stamp_key,
    tiny_checkpoint_fixture,
    wait_until,
)

pytestmark = [pytest.mark.ros, pytest.mark.slow]

STARTUP_S = 90.0
OUTPUT_S = 15.0
K = np.array(TINY_K)
RNG = np.random.default_rng(5)


def _image(w: int = 64, h: int = 48) -> np.ndarray:
    return RNG.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


checkpoint = tiny_checkpoint_fixture()
ros = ros_client_fixture("motpose_usage_client")


@contextmanager
def node(ros, log_path, params, name: str, params_file: bool = True, **harness_kwargs):
    """The node under its own name (so that tests never share lifecycle services) with a harness."""
    proc = NodeProcess(params, log_path=log_path,
                       params_file=REPO / "config" / "node.yaml" if params_file else None,
                       remaps={"__node": name, "image": f"{name}/image",
                               "camera_info": f"{name}/camera_info"})
    harness = NodeHarness(ros, node_name=name, image_topic=f"{name}/image", **harness_kwargs)
    # the harness's camera_info publisher is on camera_info: one on the node's remapped topic instead
    from sensor_msgs.msg import CameraInfo

    harness.node.destroy_publisher(harness.info_pub)
    harness.info_pub = harness.node.create_publisher(CameraInfo, f"{name}/camera_info",
                                                     harness.image_pub.qos_profile)
    try:
        yield proc, harness
    finally:
        harness.close()
        proc.stop()


def _status(harness, predicate, timeout: float = 10.0):
    """The first diagnostics status of the harness's node for which predicate(status, values) holds."""
    found = []

    def check() -> bool:
        for msg in harness.diagnostics.messages:
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                if status.name.startswith(f"{harness.name}:") and predicate(status, values):
                    found.append((status, values))
                    return True
        return False

    return found[0] if wait_until(check, timeout) else (None, None)


# ---- item 1: a refused transition ---------------------------------------------------------------


def test_refused_lifecycle_transition_answers_false_and_the_node_keeps_running(ros, checkpoint, tmp_path):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    with node(ros, tmp_path / "node.log", {"checkpoint": str(checkpoint)}, "usernode") as (proc, h):
        assert h.wait_ready(STARTUP_S), f"{proc.report()}\n{h.graph()}"
        assert change_state(h.node, "/usernode", "deactivate"), proc.report()
        for transition in (Transition(id=Transition.TRANSITION_DEACTIVATE), Transition(label="deactivate"),
                           Transition(id=250)):
            response = call_service(h.node, ChangeState, "/usernode/change_state",
                                    ChangeState.Request(transition=transition), 10.0, retry=False)
            assert response is not None, proc.report()
            assert response.success is False
        time.sleep(0.5)
        assert proc.alive(), proc.report()
        assert lifecycle_state(h.node, "/usernode") == "inactive"
        log = proc.log()
        assert "lifecycle transition refused: 'deactivate' is not a transition from state 'inactive'" in log
        assert "'id 250' is not a transition" in log
        assert "RCLError" not in log
        # and it still works
        assert change_state(h.node, "/usernode", "activate"), proc.report()
        assert h.wait_ready(OUTPUT_S)
        assert h.send_and_wait(_image(), 10.0, "cam", K=K, timeout=OUTPUT_S) is not None, proc.report()


# ---- item 2: lossless means lossless --------------------------------------------------------------


def test_lossless_alone_loses_no_frame_of_a_reliable_publisher(ros, checkpoint, tmp_path):
    """The issue's case: only -p lossless:=true (no params file), 13 bgr8 640x480 frames at 15 Hz from
    a reliable publisher of depth 100. Before, 4 of 13 never got detections."""
    params = {"checkpoint": str(checkpoint), "score_threshold": 0.0, "lossless": True}
    with node(ros, tmp_path / "node.log", params, "lossless_user", params_file=False,
              reliable_input=True, input_depth=100) as (proc, h):
        assert h.wait_ready(STARTUP_S), f"{proc.report()}\n{h.graph()}"
        bgr = [_image(640, 480) for _ in range(3)]
        keys = []
        for i in range(13):
            msg = image_msg(bgr[i % 3], "bgr8", 20.0 + i / 15.0, "cam_lossless")
            keys.append(h.send(msg=msg))
            time.sleep(1 / 15)
        assert wait_until(lambda: all(h.outputs_for(k) is not None for k in keys), 60.0), proc.report()
        assert [stamp_key(m.header.stamp) for m in h.out["detections"].messages] == keys
        _, values = _status(h, lambda s, v: int(v.get("frames_processed", 0)) == 13)
        assert values is not None
        assert values["input_qos"] == "reliable, keep last 100, auto"
        assert values["dropped_frames"] == "0" and values["frames_lost_upstream"] == "0"
        # a best-effort publisher, which the reliable subscription cannot hear, is named in a warning
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image

        lossy = h.node.create_publisher(Image, "lossless_user/image",
                                        QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        try:
            warning = ("publisher(s) motpose_usage_client offer best effort, which the reliable "
                       "subscription (reliable, keep last 100, auto) does not receive")
            assert proc.wait_for_log(warning, OUTPUT_S), proc.report()
        finally:
            h.node.destroy_publisher(lossy)


@pytest.mark.parametrize(("params", "words"), [
    ({"lossless": True, "qos_reliability": "best_effort"},
     "lossless: true contradicts qos_reliability: best_effort"),
    ({"lossless": True, "qos_depth": 5}, "lossless: true needs qos_depth 0 (auto: queue_limit) or >= 10"),
    ({"known_objects": "003_cracker_box"},
     "known_objects must be a list of object names or ids, got the string"),
])
def test_contradictory_or_mistyped_parameters_stop_the_node_with_a_reason(params, words, checkpoint,
                                                                          tmp_path):
    proc = NodeProcess({"checkpoint": str(checkpoint), **params}, log_path=tmp_path / "node.log",
                       params_file=REPO / "config" / "node.yaml")
    try:
        assert proc.wait_exit(STARTUP_S) == 2, proc.report()
        assert words in proc.log()
    finally:
        proc.stop()


# ---- items 3, 4 (reset rule) and 8 on one live node with the default parameters --------------------


def test_losses_and_rejections_warn_and_a_lost_frame_does_not_reset(ros, checkpoint, tmp_path):
    params = {"checkpoint": str(checkpoint), "score_threshold": 0.0}  # max_gap_s: the default 0.5
    with node(ros, tmp_path / "node.log", params, "live_user", reliable_input=True,
              input_depth=50) as (proc, h):
        assert h.wait_ready(STARTUP_S), f"{proc.report()}\n{h.graph()}"
        # the node's auto QoS follows this reliable publisher (so that no frame of the test is lost)
        status, _ = _status(h, lambda s, v: v.get("input_qos", "").startswith("reliable"), OUTPUT_S)
        assert status is not None, proc.report()
        img = _image()
        period = 1 / 3  # a 3 Hz camera
        stamps = [100.0 + i * period for i in range(5)]
        stamps.append(stamps[-1] + 2 * period)  # one frame lost: a gap of 0.667 s > max_gap_s 0.5
        stamps.append(stamps[-1] + period)
        for i, stamp in enumerate(stamps):
            assert h.send_and_wait(img, stamp, "cam_3hz", K=K if i == 0 else None, timeout=OUTPUT_S,
                                   tries=1) is not None, proc.report()
        assert "temporal buffer reset" not in proc.log()
        status, values = _status(h, lambda s, v: int(v.get("frames_lost_upstream", 0)) >= 1)
        assert status is not None, proc.report()
        assert values["frames_lost_upstream"] == "1" and values["buffer_resets"] == "0"
        status, values = _status(h, lambda s, v: v.get("lost_upstream_in_period") == "1")
        assert status.level == status.WARN
        assert status.message == "frames lost before the node (gaps in the stamps)"
        assert abs(float(values["frame_period_ms"]) - 333.3) < 1.0
        assert "about 1 frame(s) lost before the node" in proc.log()
        # five periods without a frame: more than max_gap_s and 2.5 periods, a reset
        assert h.send_and_wait(img, stamps[-1] + 5 * period, "cam_3hz", timeout=OUTPUT_S,
                               tries=1) is not None
        reset = "temporal buffer reset: gap of 1.667 s exceeds max_gap_s 0.5 and the 0.833 s"
        assert wait_until(lambda: reset in proc.log(), OUTPUT_S), proc.report()

        # a rejected frame raises the level too (in a period of its own)
        time.sleep(1.5 * 1.0)
        h.diagnostics.clear()
        bad = image_msg(img, "rgb8", 200.0, "cam_3hz")
        bad.encoding = "bayer_grbg42"
        h.send(msg=bad)
        status, _ = _status(h, lambda s, v: v.get("bad_in_period") == "1")
        assert status is not None and status.level == status.WARN
        assert status.message == "rejected frames (bad images, see the log)"

        # a camera_info of another size: K is scaled, with one warning naming both sizes
        h.info_pub.publish(camera_info_msg(K * 2, 128, 96, 201.0, "cam_3hz"))
        time.sleep(0.3)
        for i in range(3):
            assert h.send_and_wait(img, 201.0 + i * period, "cam_3hz", timeout=OUTPUT_S) is not None
        warning = "is for 128x96 images but the images are 64x48: K is scaled to the image"
        assert proc.log().count(warning) == 1, proc.report()

        # known_objects: a plain string is refused at runtime and the parameter keeps its type
        [res] = set_parameters(h.node, "/live_user", {"known_objects": "003_cracker_box"})
        assert not res.successful and "got the string '003_cracker_box'" in res.reason
        [res] = set_parameters(h.node, "/live_user", {"known_objects": ["003_cracker_box"]})
        assert res.successful, res.reason
        assert proc.alive()


# ---- item 4: the default transport on one machine ---------------------------------------------------


def test_raw_640x480_stream_from_a_default_qos_driver_arrives_with_the_default_parameters(ros, checkpoint,
                                                                                          tmp_path):
    """A camera driver with rclpy's default QoS (reliable, keep last 10) and Fast DDS's default
    transports at 30 Hz. With the old defaults (best effort, keep last 1) about 3/4 of such frames were
    lost between the processes (benchmarks/transport.json); auto QoS subscribes reliable, keep last 5
    (keep last 1 lost a few frames of 60 here: the executor waited for the GIL while the next arrived)."""
    params = {"checkpoint": str(checkpoint), "score_threshold": 0.0}
    with node(ros, tmp_path / "node.log", params, "camera_user", reliable_input=True,
              input_depth=10) as (proc, h):
        assert h.wait_ready(STARTUP_S), f"{proc.report()}\n{h.graph()}"
        status, _ = _status(h, lambda s, v: v.get("input_qos", "").startswith("reliable"), OUTPUT_S)
        assert status is not None, proc.report()
        h.diagnostics.clear()
        frames = [_image(640, 480) for _ in range(3)]
        n = 60
        start = time.monotonic()
        for i in range(n):
            while time.monotonic() < start + i / 30:
                time.sleep(0.001)
            h.send(msg=image_msg(frames[i % 3], "bgr8", 300.0 + i / 30, "cam_30hz"))
        status, values = _status(h, lambda s, v: int(v.get("frames_received", 0)) >= n - 1, 20.0)
        last = [{kv.key: kv.value for kv in s.values} for m in h.diagnostics.messages[-1:] for s in m.status]
        assert values is not None, (proc.log(), last)  # < 2 % lost (before: about 75 %)
        assert values["input_qos"] == "reliable, keep last 5, auto"


# ---- item 9: TF ---------------------------------------------------------------------------------------


def test_publish_tf_puts_every_detection_under_the_image_frame(ros, checkpoint, tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    from motpose_core.catalog import load_catalog

    catalog = load_catalog()
    params = {"checkpoint": str(checkpoint), "score_threshold": 0.0, "publish_tf": True}
    tf = Collector(ros.node, TFMessage, "/tf", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    try:
        with node(ros, tmp_path / "node.log", params, "tf_user") as (proc, h):
            assert h.wait_ready(STARTUP_S), f"{proc.report()}\n{h.graph()}"
            assert tf.wait_for_publisher(OUTPUT_S)
            out = h.send_and_wait(_image(), 400.0, "camera_color_optical_frame", K=K, timeout=OUTPUT_S)
            assert out is not None, proc.report()
            key = stamp_key(out["detections"].header.stamp)

            def of_frame() -> list:
                return [m for m in tf.messages
                        if m.transforms and stamp_key(m.transforms[0].header.stamp) == key]

            assert wait_until(lambda: bool(of_frame()), OUTPUT_S), proc.report()
            [msg] = of_frame()
            dets = out["detections"].detections
            assert len(msg.transforms) == len(dets) > 0
            by_child = {t.child_frame_id: t for t in msg.transforms}
            for det in dets:
                name = det.results[0].hypothesis.class_id
                assert name in {o.name for o in catalog.objects}
                t = by_child[f"{name}_{det.id}"]
                assert t.header.frame_id == "camera_color_optical_frame"
                p, q = det.bbox.center.position, det.bbox.center.orientation
                assert (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z) == \
                    (p.x, p.y, p.z)
                assert (t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z,
                        t.transform.rotation.w) == (q.x, q.y, q.z, q.w)
    finally:
        ros.node.destroy_subscription(tf.subscription)


def test_no_tf_by_default(ros, checkpoint, tmp_path):
    with node(ros, tmp_path / "node.log", {"checkpoint": str(checkpoint)}, "notf_user") as (proc, h):
        assert h.wait_ready(STARTUP_S), f"{proc.report()}\n{h.graph()}"
        assert ros.node.get_publishers_info_by_topic("/tf") == []


# ---- item 8: replay through the node honours ROS_DOMAIN_ID ---------------------------------------------


def test_replay_through_node_runs_on_the_environments_domain(checkpoint, tmp_path, monkeypatch):
    """A subscriber on the domain of ROS_DOMAIN_ID (not the replay's private one) hears the replayed
    node's detections; --private-domain still gives the private, localhost-only one."""
    from vision_msgs.msg import Detection3DArray

    from motpose_ros.offline.node_client import private_domain_id
    from motpose_ros.offline.replay import ReplaySettings, replay
    from motpose_ros.offline.replay_node import PRIVATE_DOMAIN, NodeRunner, node_domain

    domain = 1 + (private_domain_id() + 50) % 101  # never the private domain of this process
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    assert node_domain(None) == (domain, False) and node_domain(PRIVATE_DOMAIN) == (private_domain_id(), True)
    bag = foreign_bag(tmp_path / "bag")
    with RosTestContext("domain_listener", domain_id=domain) as listener:
        heard = Collector(listener.node, Detection3DArray, "/motpose/detections", 100)
        node_ready = NodeRunner.wait_ready

        def ready_and_heard(self) -> None:
            # the node's outputs are volatile: the replay starts once this listener has found them too
            node_ready(self)
            assert wait_until(lambda: heard.subscription.get_publisher_count() > 0, OUTPUT_S), \
                "the listener on ROS_DOMAIN_ID never discovered the replayed node"
            # DDS matches the two ends separately: the node's writer may learn of this reader a moment
            # after the reader learned of it (CI once heard 0 of 4 frames after the check above)
            time.sleep(1.0)

        monkeypatch.setattr(NodeRunner, "wait_ready", ready_and_heard)
        res = replay(bag, ReplaySettings(checkpoint, score_threshold=0.0), out=tmp_path / "out",
                     through_node=True, progress=False, log=lambda _: None)
        assert res.frames == 4
        # heard here while the replay ran (the listener spins in its own thread)
        assert wait_until(lambda: heard.count() >= 4, OUTPUT_S), heard.count()
