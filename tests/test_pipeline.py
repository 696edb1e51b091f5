"""`FramePipeline` (the node's per-frame logic) without DDS: temporal-buffer resets and their reasons,
marker bookkeeping (DELETE for vanished ids, DELETEALL after a reset), camera handling, the window
and temporal_fusion parameters, and the asked-for outputs."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("vision_msgs.msg")
pytest.importorskip("torch")

from ros_helpers import TINY_K, camera_info_msg, image_msg, tiny_checkpoint_fixture
from visualization_msgs.msg import Marker

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.geometry import scale_intrinsics
from motpose_core.model.streaming import StreamingPredictor
from motpose_ros.runtime.params import NodeParams
from motpose_ros.runtime.pipeline import FRAME_OUTPUTS, FramePipeline, fallback_camera

CATALOG = load_catalog()
W, H = 64, 48
IMAGE = np.random.default_rng(3).integers(0, 256, size=(H, W, 3), dtype=np.uint8)


checkpoint = tiny_checkpoint_fixture()  # window 4, 8 queries


def _pipeline(checkpoint, resets=None, fallbacks=None, **params) -> FramePipeline:
    values = {"checkpoint": str(checkpoint), "score_threshold": 0.0, "max_gap_s": 1.0, **params}
    on_reset = resets.append if resets is not None else None
    on_fallback = (lambda K, size: fallbacks.append((K, size))) if fallbacks is not None else None
    pipeline = FramePipeline(NodeParams(**values), CATALOG, on_reset=on_reset, on_fallback=on_fallback)
    pipeline.predictor.duplicate_iou = None  # every query: the random model's are near duplicates
    return pipeline


def _step(pipeline, stamp: float, frame_id: str = "cam", image: np.ndarray = IMAGE, outputs=FRAME_OUTPUTS):
    return pipeline.process(image_msg(image, "rgb8", stamp, frame_id).header, image, outputs)


def _markers(result) -> list[tuple[int, str, int]]:
    return [(m.action, m.ns, m.id) for m in result.messages["markers"].markers]


def test_reset_rules_and_reasons(checkpoint):
    resets: list[str] = []
    p = _pipeline(checkpoint, resets)
    first_ids = set()
    for i in range(5):  # consecutive frames: the window fills up to 4, no reset
        first_ids |= set(_step(p, 10.0 + 0.1 * i).track_ids)
        assert p.predictor.frames_in_window == min(i + 1, 4)
    assert resets == []
    cases = [
        (dict(stamp=9.0), "time jumped backwards by 1.400 s"),
        (dict(stamp=11.5), "gap of 2.500 s exceeds max_gap_s 1.0"),
        (dict(stamp=11.6, frame_id="other"), "frame_id changed from 'cam' to 'other'"),
        (dict(stamp=11.7, frame_id="other", image=np.zeros((72, 96, 3), np.uint8)),
         "resolution changed from 64x48 to 96x72"),
    ]
    seen = first_ids
    for kwargs, reason in cases:
        result = _step(p, **kwargs)
        assert resets[-1] == reason
        assert p.predictor.frames_in_window == 1  # the buffer was emptied before this frame
        assert not seen & set(result.track_ids)  # tracker reset: only new ids
        seen |= set(result.track_ids)
    assert len(resets) == len(cases)
    p.max_gap_s = 5.0  # runtime change: a 3 s gap is now fine
    _step(p, 14.7, "other", np.zeros((72, 96, 3), np.uint8))
    assert len(resets) == len(cases) and p.predictor.frames_in_window == 2


def test_marker_bookkeeping(checkpoint):
    p = _pipeline(checkpoint, [])
    first = _step(p, 1.0)
    assert len(first.detections) == 8 and all(a == Marker.ADD for a, _, _ in _markers(first))
    assert sorted(i for _, ns, i in _markers(first) if ns == "boxes") == sorted(first.track_ids)

    p.predictor.score_threshold = 1.0  # no detection: every id vanished -> DELETE in both namespaces
    gone = _step(p, 1.1)
    assert gone.detections == [] and gone.track_ids == []
    expected = [(Marker.DELETE, ns, tid) for tid in sorted(first.track_ids) for ns in ("boxes", "labels")]
    assert _markers(gone) == expected
    assert _markers(_step(p, 1.2)) == []  # deleted once only

    p.predictor.score_threshold = 0.0
    again = _step(p, 1.3)
    assert [a for a, _, _ in _markers(again)] == [Marker.ADD] * 16
    reset = _step(p, 0.5)  # time jump back: DELETEALL first, no DELETE for the old ids
    assert _markers(reset)[0] == (Marker.DELETEALL, "", 0)
    assert [a for a, _, _ in _markers(reset)[1:]] == [Marker.ADD] * 16
    assert Marker.DELETEALL not in [a for a, _, _ in _markers(_step(p, 0.6))]


def test_markers_not_asked_for_still_tracked(checkpoint):
    p = _pipeline(checkpoint, [])
    shown = _step(p, 1.0)
    p.predictor.score_threshold = 1.0
    hidden = _step(p, 1.1, outputs=("poses",))
    assert list(hidden.messages) == ["poses"]
    assert _markers(_step(p, 1.2)) == []  # the ids vanished while markers were not built
    p.predictor.score_threshold = 0.0
    _step(p, 0.1, outputs=())  # a reset while markers are not asked for ...
    later = _step(p, 0.2)
    assert _markers(later)[0] == (Marker.DELETEALL, "", 0)  # ... is cleared with the next markers
    assert not set(shown.track_ids) & set(later.track_ids)


def test_outputs_and_headers(checkpoint):
    p = _pipeline(checkpoint, [])
    result = _step(p, 3.25, "cam_x")
    assert list(result.messages) == list(FRAME_OUTPUTS)
    for name in ("poses", "detections", "detections_2d", "debug_image"):
        header = result.messages[name].header
        assert header.frame_id == "cam_x" and (header.stamp.sec, header.stamp.nanosec) == (3, 250_000_000)
    assert len(result.messages["poses"].poses) == len(result.messages["detections"].detections) == 8
    assert [d.id for d in result.messages["detections"].detections] == [str(t) for t in result.track_ids]
    image = result.messages["debug_image"]
    assert (image.width, image.height, image.encoding) == (W, H, "rgb8")
    assert result.model_ms > 0.0
    assert list(_step(p, 3.3, outputs=("markers", "detections")).messages) == ["detections", "markers"]
    emitted = []
    header = image_msg(IMAGE, "rgb8", 3.35, "cam_x").header
    emitting = p.process(header, IMAGE, ("debug_image", "poses", "markers"),
                         emit=lambda name, msg: emitted.append((name, msg)))
    assert [name for name, _ in emitted] == ["poses", "markers", "debug_image"]  # poses first
    assert all(msg is emitting.messages[name] for name, msg in emitted)
    with pytest.raises(ValueError, match="unknown outputs"):
        _step(p, 3.4, outputs=("pose",))


def test_camera_info_and_fallback(checkpoint):
    fallbacks: list = []
    p = _pipeline(checkpoint, [], fallbacks)
    assert p.camera is None
    big = np.zeros((2 * H, 2 * W, 3), np.uint8)
    fallback = _step(p, 1.0, image=big)
    _step(p, 1.1, image=big)
    assert len(fallbacks) == 1  # warned once
    np.testing.assert_allclose(fallbacks[0][0], TINY_K)
    assert fallbacks[0][1] == (W, H)
    np.testing.assert_allclose(fallback.K, scale_intrinsics(np.array(TINY_K), 2.0, 2.0))

    K = np.array([[70.0, 0.0, 30.0], [0.0, 72.0, 20.0], [0.0, 0.0, 1.0]])
    assert p.set_camera_info(camera_info_msg(K, W, H)) is True
    assert p.set_camera_info(camera_info_msg(K, W, H)) is False
    np.testing.assert_allclose(_step(p, 1.2, image=big).K, scale_intrinsics(K, 2.0, 2.0))
    np.testing.assert_allclose(_step(p, 1.3).K, K)
    p.reset()
    assert p.camera is not None and p.predictor.frames_in_window == 0
    carried = FramePipeline(NodeParams(checkpoint=str(checkpoint)), CATALOG, camera=p.camera)
    np.testing.assert_allclose(_step(carried, 1.0).K, K)


@pytest.mark.parametrize("extra", [{}, {"camera_K": TINY_K, "image_size": 64},
                                   {"camera_K": "K", "image_size": [W, H]},
                                   {"camera_K": [[1.0, 2.0]], "image_size": [W, H]},
                                   {"camera_K": TINY_K, "image_size": [W, -H]}])
def test_malformed_checkpoint_camera_falls_back_to_f_train(checkpoint, extra):
    _, cfg, _ = load_checkpoint(checkpoint)
    K, size = fallback_camera(cfg, extra)
    assert size == cfg.image_size
    assert K[0, 0] == K[1, 1] == cfg.f_train


@pytest.mark.parametrize(("params", "window"), [
    ({}, 4),
    ({"window": 2}, 2),
    ({"window": 1}, 1),
    ({"temporal_fusion": False}, 1),
    ({"window": 3, "temporal_fusion": False}, 1),
])
def test_window_parameters(checkpoint, params, window):
    p = _pipeline(checkpoint, [], **params)
    assert p.predictor.window == window
    for i in range(5):
        _step(p, 1.0 + 0.1 * i)
    assert p.predictor.frames_in_window == window


def test_streaming_predictor_window_argument(checkpoint):
    model, cfg, _ = load_checkpoint(checkpoint)
    assert StreamingPredictor(model, CATALOG).window == cfg.window == 4
    with pytest.raises(ValueError, match="window 9 exceeds the model's trained window 4"):
        _pipeline(checkpoint, window=9)
    for bad in (0, -1, 2.0):
        with pytest.raises(ValueError, match="window must be a positive integer"):
            StreamingPredictor(model, CATALOG, window=bad)
    images = [IMAGE, IMAGE[::-1].copy(), IMAGE[:, ::-1].copy()]
    full = StreamingPredictor(model, CATALOG, score_threshold=0.0)
    short = StreamingPredictor(model, CATALOG, score_threshold=0.0, window=2)
    single = StreamingPredictor(model, CATALOG, score_threshold=0.0, window=1)
    K = np.array(TINY_K)
    for image in images:
        full.step_raw(image, K)
        out_short, out_single = short.step_raw(image, K), single.step_raw(image, K)
    assert (full.frames_in_window, short.frames_in_window, single.frames_in_window) == (3, 2, 1)
    ref_short = StreamingPredictor(model, CATALOG)  # window 2 = the last two frames only
    ref_short.step_raw(images[1], K)
    assert np.allclose(ref_short.step_raw(images[2], K)["pred_t"], out_short["pred_t"], atol=1e-6)
    ref_single = StreamingPredictor(model, CATALOG).step_raw(images[2], K)
    assert np.allclose(ref_single["pred_t"], out_single["pred_t"], atol=1e-6)
    assert model.cfg.window == 4  # the model's config is left alone
