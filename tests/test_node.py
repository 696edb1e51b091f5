"""motpose_node end to end with real DDS traffic: the node runs as a separate process
(`python -m motpose_ros.runtime.node --ros-args ...`), images are published from this process and the
outputs received here.

Most tests use a tiny randomly initialised model with score_threshold 0, so every query gives a
detection; the node's outputs are compared with the same model run in this process
(`reference_detections`), which checks image conversion, K handling, temporal buffer and pose
conversion at once. `test_fitted_model_poses_close_to_the_truth` runs a tiny model fitted in the
test session to a few toy frames with ground truth (tests/fitting.py) at the node's default score
threshold and checks the published poses against the same model in this process and against
that truth.
"""

from __future__ import annotations

import array
import time
from contextlib import contextmanager
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("vision_msgs.msg")
pytest.importorskip("torch")

from fitting import K_TOY, rotation_error_deg
from fitting import H as TOY_H
from fitting import W as TOY_W
from ros_helpers import (
    REPO,
    TINY_K,
    NodeHarness,
    NodeProcess,
    camera_info_msg,
    change_state,
    get_parameter,
    image_msg,
    lifecycle_state,
    ros_client_fixture,
    set_parameters,
    stamp_key,
    stamp_msg,
    tiny_checkpoint_fixture,
    wait_until,
)
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CompressedImage
from visualization_msgs.msg import Marker

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import save_checkpoint
from motpose_ros.runtime.params import NodeParams

pytestmark = [pytest.mark.ros, pytest.mark.slow]

STARTUP_S = 90.0  # node start: two interpreter starts, torch import, model load, DDS discovery
OUTPUT_S = 15.0
NODE = "/motpose_node"
K = np.array(TINY_K)
W, H = 64, 48
CATALOG = load_catalog()
RNG = np.random.default_rng(1)


def _images(n: int, w: int = W, h: int = H) -> list[np.ndarray]:
    return [RNG.integers(0, 256, size=(h, w, 3), dtype=np.uint8) for _ in range(n)]


checkpoint = tiny_checkpoint_fixture()
ros = ros_client_fixture("motpose_node_test_client")


@contextmanager
def running_node(ros, log_path, params, ready: bool = True, compressed: bool = False,
                 remaps: dict[str, str] | None = None, **harness_kwargs):
    proc = NodeProcess(params, log_path=log_path, params_file=REPO / "config" / "node.yaml", remaps=remaps)
    harness = NodeHarness(ros, **harness_kwargs)
    try:
        if ready:
            assert harness.wait_ready(STARTUP_S, compressed), \
                f"node not ready: {proc.report()}\n{harness.graph()}"
        yield proc, harness
    finally:
        harness.close()
        proc.stop()


@pytest.fixture(scope="module")
def live(ros, checkpoint, tmp_path_factory):
    """One live-mode node (config/node.yaml defaults: auto QoS, i.e. best effort for this best-effort
    harness, keep last 5) for several tests."""
    log = tmp_path_factory.mktemp("live") / "node.log"
    params = {"checkpoint": str(checkpoint), "score_threshold": 0.0, "max_gap_s": 1.0}
    with running_node(ros, log, params) as pair:
        yield pair


def reference_detections(checkpoint, images, K_frames, known=None, score_threshold: float = 0.0,
                         duplicate_iou: float | None = NodeParams().duplicate_iou):
    """The detections of the same model in this process, frame by frame from an empty buffer."""
    from motpose_core.checkpoint import load_checkpoint
    from motpose_core.model.streaming import StreamingPredictor

    model, _, _ = load_checkpoint(checkpoint)
    predictor = StreamingPredictor(model, CATALOG, score_threshold=score_threshold, known_objects=known,
                                   duplicate_iou=duplicate_iou)
    return [predictor.step(img, k) for img, k in zip(images, K_frames, strict=True)]


def _quat_R(pose) -> np.ndarray:
    q = pose.orientation
    return Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()


def match_detection(msg_det, candidates, tol: float = 1e-3):
    """The candidate (model Detection or ground-truth object) of the same class nearest to a
    vision_msgs Detection3D, when within `tol` metres; None otherwise."""
    name = msg_det.results[0].hypothesis.class_id
    p = msg_det.bbox.center.position
    xyz = np.array([p.x, p.y, p.z])
    same = [c for c in candidates if CATALOG[int(c.obj_id)].name == name]
    if not same:
        return None
    best = min(same, key=lambda c: float(np.linalg.norm(np.asarray(c.t) - xyz)))
    return best if np.linalg.norm(np.asarray(best.t) - xyz) <= tol else None


def _assert_header(header, stamp: float, frame_id: str) -> None:
    assert header.frame_id == frame_id
    assert stamp_key(header.stamp) == stamp_key(stamp_msg(stamp))


def _assert_same_as_model(out, expected) -> None:
    dets = out["detections"].detections
    assert len(dets) == len(expected)
    np.testing.assert_allclose(sorted(d.results[0].hypothesis.score for d in dets),
                               sorted(e.score for e in expected), atol=1e-4)
    for d in dets:
        ref = match_detection(d, expected)
        assert ref is not None, "a published detection the model did not produce"
        assert d.results[0].hypothesis.score == pytest.approx(ref.score, abs=1e-4)
        np.testing.assert_allclose(_quat_R(d.bbox.center), ref.R, atol=1e-3)


def _wait_camera_info(proc, harness, frame_id: str) -> None:
    def sent_and_logged() -> bool:
        harness.info_pub.publish(camera_info_msg(K, W, H, 0.0, frame_id))
        return "camera_info received" in proc.log()

    assert wait_until(sent_and_logged, OUTPUT_S, period=0.2), proc.report()


def _diagnostic_values(harness, predicate, timeout: float = 5.0) -> dict[str, str] | None:
    """Key/values of the first diagnostics status of the harness's node for which `predicate(values)`
    holds."""
    found: dict[str, str] = {}

    def check() -> bool:
        for msg in harness.diagnostics.messages:
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                if status.name.startswith(f"{harness.name}:") and predicate(values):
                    found.update(values)
                    return True
        return False

    return found if wait_until(check, timeout) else None


# ---- live node ---------------------------------------------------------------------------------


def test_outputs_match_the_model_and_copy_headers(live, checkpoint):
    proc, h = live
    _wait_camera_info(proc, h, "cam_a")
    images = _images(6)
    stamps = [10.0 + 0.1 * i for i in range(6)]
    outs = []
    for img, stamp in zip(images, stamps, strict=True):
        out = h.send_and_wait(img, stamp, "cam_a", K=K, timeout=OUTPUT_S)
        assert out is not None, f"no output for stamp {stamp}:\n{proc.report()}"
        outs.append(out)
    expected = reference_detections(checkpoint, images, [K] * len(images))
    for out, exp, stamp in zip(outs, expected, stamps, strict=True):
        _assert_same_as_model(out, exp)
        for name in ("poses", "detections", "detections_2d"):
            _assert_header(out[name].header, stamp, "cam_a")
        dets, poses = out["detections"].detections, out["poses"].poses
        assert len(dets) == len(poses) == len(out["detections_2d"].detections) == len(exp) >= 1
        ids = [d.id for d in dets]
        assert all(ids) and len(set(ids)) == len(ids)
        for det, pose, det2 in zip(dets, poses, out["detections_2d"].detections, strict=True):
            _assert_header(det.header, stamp, "cam_a")
            _assert_header(det2.header, stamp, "cam_a")
            assert pose == det.bbox.center == det.results[0].pose.pose
            name = det.results[0].hypothesis.class_id
            size = CATALOG[CATALOG.resolve(name)].size_m
            assert (det.bbox.size.x, det.bbox.size.y, det.bbox.size.z) == pytest.approx(tuple(size))
            assert det2.id == det.id and det2.results[0].hypothesis.class_id == name
        adds = [m for m in out["markers"].markers if m.action == Marker.ADD]
        assert len(adds) == 2 * len(dets)
        for m in out["markers"].markers:
            _assert_header(m.header, stamp, "cam_a")
    assert h.label_info.wait_for_count(1, OUTPUT_S)
    info = h.label_info.messages[-1]
    assert [c.class_name for c in info.class_map] == CATALOG.names and info.threshold == pytest.approx(0.0)
    values = _diagnostic_values(h, lambda v: int(v.get("frames_processed", 0)) >= 6)
    assert values is not None
    for key in ("rate_hz", "latency_ms_p50", "model_ms_p50", "dropped_frames", "frames_received"):
        assert key in values
    assert values["camera_info"] == "received"


def test_ids_stable_for_a_static_scene(live):
    proc, h = live
    [img] = _images(1)
    ids = []
    for i in range(7):
        out = h.send_and_wait(img, 50.0 + 0.1 * i, "cam_static", K=K, timeout=OUTPUT_S)
        assert out is not None, proc.report()
        ids.append([d.id for d in out["detections"].detections])
    for later in ids[4:]:  # the window (T=4) is full: same input, same output, same ids
        assert later == ids[3]


def test_temporal_buffer_resets(live, checkpoint):
    proc, h = live
    imgs = _images(4)
    first = [h.send_and_wait(img, 20.0 + 0.1 * i, "cam_reset", K=K, timeout=OUTPUT_S)
             for i, img in enumerate(imgs)]
    assert all(first), proc.report()
    before_ids = {d.id for out in first for d in out["detections"].detections}
    [back_img, gap_img, frame_img] = _images(3)
    back = h.send_and_wait(back_img, 19.0, "cam_reset", K=K, timeout=OUTPUT_S)
    assert back is not None
    assert wait_until(lambda: "time jumped backwards" in proc.log(), 5.0), proc.report()
    # after the reset the output is the single-frame output of that image (empty buffer)
    [fresh] = reference_detections(checkpoint, [back_img], [K])
    _assert_same_as_model(back, fresh)
    assert back["markers"].markers[0].action == Marker.DELETEALL
    assert not before_ids & {d.id for d in back["detections"].detections}  # tracker reset: new ids
    assert h.send_and_wait(gap_img, 25.0, "cam_reset", K=K, timeout=OUTPUT_S) is not None
    assert h.send_and_wait(frame_img, 25.1, "cam_reset_2", K=K, timeout=OUTPUT_S) is not None
    [big] = _images(1, 96, 72)
    assert h.send_and_wait(big, 25.2, "cam_reset_2", timeout=OUTPUT_S) is not None
    log = proc.log()
    for words in ("exceeds max_gap_s", "frame_id changed from 'cam_reset' to 'cam_reset_2'",
                  "resolution changed from 64x48 to 96x72"):
        assert words in log
    assert "temporal buffer reset" in log


def test_bad_messages_are_logged_and_skipped(live):
    proc, h = live
    [img] = _images(1)
    assert h.send_and_wait(img, 60.0, "cam_bad", K=K, timeout=OUTPUT_S) is not None
    wrong_size = image_msg(img, "rgb8", 60.1, "cam_bad")
    wrong_size.data = array.array("B", bytes(100))
    unknown = image_msg(img, "rgb8", 60.2, "cam_bad")
    unknown.encoding = "bayer_grbg42"
    empty = image_msg(img, "rgb8", 60.3, "cam_bad")
    empty.data = array.array("B")
    bad_keys = []
    for msg in (wrong_size, unknown, empty, wrong_size, unknown):  # three kinds, two of them twice
        bad_keys.append(h.send(msg=msg))
        time.sleep(0.2)
    nan_info = camera_info_msg(K, W, H, 60.35, "cam_bad")
    nan_info.k = [float("nan")] * 9
    h.info_pub.publish(nan_info)
    time.sleep(0.3)
    # the node is still running and still answers, with the last valid K
    out = h.send_and_wait(img, 60.4, "cam_bad", timeout=OUTPUT_S)
    assert out is not None and proc.alive(), proc.report()
    assert all(h.outputs_for(k) is None for k in bad_keys)
    log = proc.log()
    assert "image skipped" in log and "camera_info skipped" in log and "non-finite" in log
    # rate-limited per kind: each kind once (one shared throttle would have hidden the second kind)
    assert log.count("image skipped") == 3, log
    for words in ("image skipped: wrong data size", "image skipped: unknown image encoding 'bayer_grbg42'",
                  "image skipped: rgb8 image 64x48 has empty data"):
        assert log.count(words) == 1, words
    values = _diagnostic_values(h, lambda v: int(v.get("bad_frames", 0)) >= 1)
    assert values is not None


def test_informed_detection_and_parameter_updates(live, checkpoint):
    proc, h = live
    can, soup = CATALOG[2].name, CATALOG[5].name
    [res] = set_parameters(h.node, NODE, {"known_objects": [can, can, "5"]})
    assert res.successful, res.reason
    imgs = _images(3)
    for i, img in enumerate(imgs):
        out = h.send_and_wait(img, 70.0 + 0.1 * i, "cam_known", K=K, timeout=OUTPUT_S)
        assert out is not None, proc.report()
        names = [d.results[0].hypothesis.class_id for d in out["detections"].detections]
        assert 1 <= len(names) <= 3 and set(names) <= {can, soup}
        assert names.count(can) <= 2 and names.count(soup) <= 1
    # the model in this process with the same filter gives the same detections
    expected = reference_detections(checkpoint, imgs, [K] * 3, known=[2, 2, 5])
    _assert_same_as_model(out, expected[-1])

    for values, words in (({"known_objects": ["no_such_object"]}, "unknown object"),
                          ({"score_threshold": 1.5}, "score_threshold must be in [0, 1]"),
                          ({"duplicate_iou": 0.0}, "duplicate_iou must be in (0, 1]"),
                          ({"pose_source": "magic"}, "pose_source"),
                          ({"checkpoint": "/tmp/other.pt"}, "cannot change while the node is active")):
        [res] = set_parameters(h.node, NODE, values)
        assert not res.successful and words in res.reason, res.reason
    assert get_parameter(h.node, NODE, "known_objects") == [can, can, "5"]
    assert get_parameter(h.node, NODE, "score_threshold") == pytest.approx(0.0)

    [res] = set_parameters(h.node, NODE, {"known_objects": []})  # back to every object
    assert res.successful, res.reason
    out = h.send_and_wait(imgs[0], 71.0, "cam_known", K=K, timeout=OUTPUT_S)
    assert out is not None
    _assert_same_as_model(out, reference_detections(checkpoint, [*imgs, imgs[0]], [K] * 4)[-1])

    # no duplicate suppression: every query of the random model (its boxes overlap) is a detection
    [res] = set_parameters(h.node, NODE, {"duplicate_iou": 1.0})
    assert res.successful, res.reason
    try:
        out = h.send_and_wait(imgs[1], 71.1, "cam_known", K=K, timeout=OUTPUT_S)
        assert out is not None
        every = reference_detections(checkpoint, [*imgs, imgs[0], imgs[1]], [K] * 5, duplicate_iou=None)[-1]
        suppressed = reference_detections(checkpoint, [*imgs, imgs[0], imgs[1]], [K] * 5)[-1]
        assert len(out["detections"].detections) == len(every) > len(suppressed)
        _assert_same_as_model(out, every)
    finally:
        [res] = set_parameters(h.node, NODE, {"duplicate_iou": NodeParams().duplicate_iou})
        assert res.successful, res.reason


def test_debug_image_while_subscribed(live):
    """Once the node has discovered a debug_image subscriber, every frame gets an overlay image
    with the frame's header. Discovery can lag behind ours on a loaded machine (the node publishes
    only to subscribers it sees), so frames are sent until the first overlay comes back."""
    proc, h = live
    debug = h.subscribe_debug_image()
    assert debug.wait_for_publisher(OUTPUT_S)
    [img] = _images(1)

    def overlay_for(stamp: float):
        key = stamp_key(stamp_msg(stamp))
        return next((m for m in debug.messages if stamp_key(m.header.stamp) == key), None)

    sent: list[float] = []
    for k in range(20):
        sent.append(80.0 + 0.1 * k)
        assert h.send_and_wait(img, sent[-1], "cam_dbg", K=K, timeout=OUTPUT_S) is not None, proc.report()
        if wait_until(lambda s=sent[-1]: overlay_for(s) is not None, 1.0):
            break
    first = next((s for s in sent if overlay_for(s) is not None), None)  # a late overlay counts too
    assert first is not None, f"no debug_image for any of {len(sent)} frames:\n{proc.report()}"
    msg = overlay_for(first)
    assert (msg.width, msg.height, msg.encoding, msg.header.frame_id) == (W, H, "rgb8", "cam_dbg")
    after = sent[-1] + 0.1  # newer than every frame sent
    assert h.send_and_wait(img, after, "cam_dbg", K=K, timeout=OUTPUT_S) is not None
    assert wait_until(lambda: overlay_for(after) is not None, OUTPUT_S), "the next frame got no overlay"


def test_live_mode_drops_frames_when_flooded(ros, checkpoint, tmp_path):
    """Reliable input with a deep queue: every frame reaches the node, which drops the ones that
    arrive while it is busy (DDS drops none), so the drops are the node's own and counted."""
    params = {"checkpoint": str(checkpoint), "score_threshold": 0.0, "max_gap_s": 1.0,
              "qos_reliability": "reliable", "qos_depth": 100}
    remaps = {"__node": "motpose_flood", "image": "flood/image"}  # apart from the module's live node
    with running_node(ros, tmp_path / "node.log", params, remaps=remaps, node_name="motpose_flood",
                      image_topic="flood/image", reliable_input=True, input_depth=100) as (_, h):
        _flood(h)


def _flood(h) -> None:
    imgs = _images(4)
    n = 40
    keys = [h.send(imgs[i % 4], 90.0 + 0.01 * i, "cam_flood") for i in range(n)]
    assert h.wait_outputs(keys[-1], OUTPUT_S) is not None, "the newest frame is always processed"
    time.sleep(0.5)
    got = [k for k in keys if h.outputs_for(k) is not None]
    assert 1 <= len(got) < n
    assert got == sorted(got)
    assert _diagnostic_values(h, lambda v: int(v.get("dropped_frames", 0)) > 0, timeout=5.0) is not None


# ---- a fitted model ----------------------------------------------------------------------------


def _truth(target) -> list[SimpleNamespace]:
    """The objects of a ToyWindows frame target as candidates for `match_detection`."""
    return [SimpleNamespace(obj_id=int(label) + 1, t=t.numpy(), R=R.numpy())
            for label, t, R in zip(target["labels"], target["t"], target["R"], strict=True)]


def test_fitted_model_poses_close_to_the_truth(ros, fitted_toy, tmp_path):
    """The toy windows the model was fitted to, sent as image sequences (one frame_id each): every
    frame gives one detection per true object, of its class, at its pose, exactly as the model in
    this process at the node's default score threshold; the window fills up (1 frame, then 2) and
    restarts with the next sequence: the first frame after that buffer reset (frame_id change) has
    its detections too, from the single-frame output a fused model is trained for (issue 23: the
    model was fitted with every frame of a window supervised, as data.random_window_length does)."""
    checkpoint = save_checkpoint(tmp_path / "fitted.pt", fitted_toy.model, fitted_toy.cfg.model,
                                 {"camera_K": K_TOY.tolist(), "image_size": [TOY_W, TOY_H]})
    symmetric = set(CATALOG.symmetric_ids())
    r_err: list[float] = []
    # own node name and image topic: the module's live node (random weights) is still running
    remaps = {"__node": "motpose_fit", "image": "fit/image"}
    with running_node(ros, tmp_path / "node.log", {"checkpoint": str(checkpoint)}, remaps=remaps,
                      node_name="motpose_fit", image_topic="fit/image") as (proc, h):
        for s, (_, targets) in enumerate(fitted_toy.data.items):
            frame_id = f"cam_toy_{s}"
            frames = fitted_toy.data.rgb_frames(s)
            expected = reference_detections(checkpoint, frames, [K_TOY] * len(frames),
                                            score_threshold=NodeParams().score_threshold)
            for k, (rgb, target) in enumerate(zip(frames, targets, strict=True)):
                stamp = 30.0 + s + 0.1 * k
                h.diagnostics.clear()
                out = h.send_and_wait(rgb, stamp, frame_id, K=K_TOY, timeout=OUTPUT_S)
                assert out is not None, f"no output for stamp {stamp}:\n{proc.report()}"
                for name in ("poses", "detections", "detections_2d"):
                    _assert_header(out[name].header, stamp, frame_id)
                _assert_same_as_model(out, expected[k])
                truth = _truth(target)
                dets = out["detections"].detections
                assert len(dets) == len(out["poses"].poses) == len(truth)
                matched = [match_detection(d, truth, tol=0.02) for d in dets]  # metres, objects at 0.5-0.7 m
                assert all(m is not None for m in matched), [d.bbox.center.position for d in dets]
                assert len({id(m) for m in matched}) == len(truth)  # one detection per true object
                for det, pose, obj in zip(dets, out["poses"].poses, matched, strict=True):
                    _assert_header(det.header, stamp, frame_id)
                    assert pose == det.bbox.center
                    if obj.obj_id not in symmetric:
                        r_err.append(rotation_error_deg(_quat_R(pose), obj.R))
                in_window = _diagnostic_values(h, lambda v, n=k + 1: v.get("frames_in_window") == str(n))
                assert in_window is not None, f"frames_in_window never {k + 1}"
    # degrees: the mean as tight as the in-process fit check (tests/test_train.py); how close the fit
    # gets one sequence is CPU-dependent (on one machine both frames of sequence 0 were 19.5 and 18.7
    # off, sequence 1's 8.3 and 5.6: mean 13.0)
    assert r_err and np.mean(r_err) < 15.0 and max(r_err) < 30.0, r_err
    assert "frame_id changed from 'cam_toy_0' to 'cam_toy_1'" in proc.log()


# ---- lifecycle, lossless, compressed -------------------------------------------------------------


def _compressed(img: np.ndarray, stamp: float, frame_id: str) -> CompressedImage:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    msg = CompressedImage(format="png", data=array.array("B", buf.tobytes()))
    msg.header.stamp, msg.header.frame_id = stamp_msg(stamp), frame_id
    return msg


LC_NODE = "/motpose_lifecycle"


def test_lifecycle_lossless_compressed(ros, checkpoint, tmp_path):
    params = {"checkpoint": str(checkpoint), "score_threshold": 0.0, "autostart": False, "lossless": True,
              "compressed": True, "qos_reliability": "reliable", "qos_depth": 100}
    # own node name and image topic: the module's live node (the same lifecycle services) still runs
    remaps = {"__node": LC_NODE[1:], "image": "lifecycle/image"}
    with running_node(ros, tmp_path / "node.log", params, ready=False, reliable_input=True,
                      input_depth=100, remaps=remaps, node_name=LC_NODE[1:],
                      image_topic="lifecycle/image") as (proc, h):
        assert lifecycle_state(h.node, LC_NODE, STARTUP_S) == "unconfigured", f"{proc.report()}\n{h.graph()}"
        waiting = f"waiting for a lifecycle manager or `ros2 lifecycle set {LC_NODE} configure`"
        assert proc.wait_for_log(waiting, OUTPUT_S), proc.report()
        assert h.compressed_pub.get_subscription_count() == 0  # not subscribed before activation
        assert change_state(h.node, LC_NODE, "configure"), proc.report()
        assert lifecycle_state(h.node, LC_NODE) == "inactive"
        assert change_state(h.node, LC_NODE, "activate"), proc.report()
        assert h.wait_ready(STARTUP_S, compressed=True), f"{proc.report()}\n{h.graph()}"

        imgs = _images(5)
        n = 30
        keys = [h.send(msg=_compressed(imgs[i % 5], 100.0 + 0.033 * i, "cam_lossless")) for i in range(n)]
        assert wait_until(lambda: all(h.outputs_for(k) is not None for k in keys), 60.0), proc.report()
        order = [stamp_key(m.header.stamp) for m in h.out["detections"].messages]
        assert order == keys  # every frame, in order
        # no camera_info was ever sent: the checkpoint's training camera, with one warning
        expected = reference_detections(checkpoint, [imgs[i % 5] for i in range(4)], [K] * 4)
        _assert_same_as_model(h.outputs_for(keys[3]), expected[3])
        assert proc.log().count("no camera_info on") == 1

        assert change_state(h.node, LC_NODE, "deactivate")
        assert lifecycle_state(h.node, LC_NODE) == "inactive"
        assert wait_until(lambda: h.compressed_pub.get_subscription_count() == 0, OUTPUT_S)
        # configured (inactive): the loaded pipeline keeps its catalogue, so a new one is refused
        [res] = set_parameters(h.node, LC_NODE, {"catalog": "/tmp/other_catalog.yaml"})
        assert not res.successful and "unconfigured" in res.reason, res.reason
        assert change_state(h.node, LC_NODE, "activate")
        assert h.wait_ready(OUTPUT_S, compressed=True)
        key = h.send(msg=_compressed(imgs[0], 200.0, "cam_lossless"))
        assert h.wait_outputs(key, OUTPUT_S) is not None, proc.report()
        assert change_state(h.node, LC_NODE, "deactivate") and change_state(h.node, LC_NODE, "cleanup")
        assert lifecycle_state(h.node, LC_NODE) == "unconfigured"
        assert proc.alive()
        # After a new activation the first image waits for a camera_info published just after it.
        assert change_state(h.node, LC_NODE, "configure") and change_state(h.node, LC_NODE, "activate")
        assert h.wait_ready(STARTUP_S, compressed=True), f"{proc.report()}\n{h.graph()}"
        late_K = K * np.array([[1.3], [1.3], [1.0]])  # not the training camera the fallback would use
        fallbacks = proc.log().count("no camera_info on")
        key = h.send(msg=_compressed(imgs[1], 300.0, "cam_late_info"))
        time.sleep(0.3)
        h.info_pub.publish(camera_info_msg(late_K, 64, 48, 300.0, "cam_late_info"))
        late = h.wait_outputs(key, OUTPUT_S)
        assert late is not None, proc.report()
        _assert_same_as_model(late, reference_detections(checkpoint, [imgs[1]], [late_K])[0])
        assert proc.log().count("no camera_info on") == fallbacks  # no fallback this time


# ---- startup validation ----------------------------------------------------------------------------


@pytest.mark.parametrize(("params", "code", "words"), [
    ({"score_threshold": 1.5}, 2, "score_threshold must be in [0, 1]"),
    ({"duplicate_iou": 1.5}, 2, "duplicate_iou must be in (0, 1]"),
    ({"known_objects": ["no_such_object"]}, 2, "unknown object 'no_such_object'"),
    ({"qos_reliability": "sometimes"}, 2, "qos_reliability must be one of"),
    ({"checkpoint": "/nonexistent/model.pt"}, 1, "checkpoint not found"),
    ({"window": 9}, 1, "window 9 exceeds the model's trained window 4"),
])
def test_invalid_parameters_stop_the_node_with_a_reason(params, code, words, checkpoint, tmp_path):
    params = {"checkpoint": str(checkpoint), **params}
    proc = NodeProcess(params, log_path=tmp_path / "node.log", params_file=REPO / "config" / "node.yaml")
    try:
        assert proc.wait_exit(STARTUP_S) == code, proc.report()
        assert words in proc.log()
    finally:
        proc.stop()


def test_diagnostics_counts_errors_per_period():
    """An inference error raises the level for its own diagnostics period only, not for good."""
    from motpose_ros.runtime.node import Stats

    stats = Stats()
    stats.count("errors")
    first = stats.take_period()
    assert first["errors_in_period"] == 1 and first["inference_errors"] == 1
    stats.processed(10.0, 8.0)
    second = stats.take_period()
    assert second["errors_in_period"] == 0 and second["inference_errors"] == 1
    assert second["latency_ms_p50"] == 10.0 and second["model_ms_p50"] == 8.0


def test_frame_queue_live_keeps_the_newest_and_lossless_is_a_bounded_fifo():
    from motpose_ros.runtime.node import FrameQueue, QueuedFrame

    frames = [QueuedFrame(i, False, float(i)) for i in range(5)]
    live = FrameQueue(lossless=False)
    assert [live.put(f) for f in frames[:3]] == [False, True, True]  # each newer frame replaces the wait
    assert len(live) == 1 and live.get(0.0).msg == 2 and live.get(0.0) is None
    lossless = FrameQueue(lossless=True, limit=3)
    assert [lossless.put(f) for f in frames] == [False, False, False, True, True]  # full: new ones drop
    assert [lossless.get(0.0).msg for _ in range(3)] == [0, 1, 2] and lossless.get(0.0) is None


def test_queue_limit_parameter_is_validated():
    from motpose_ros.runtime.params import ParamError, validate

    assert validate("queue_limit", 50) == 50
    for bad in (0, 10001, 2.5, True):
        with pytest.raises(ParamError, match="queue_limit must be"):
            validate("queue_limit", bad)
