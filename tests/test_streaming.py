"""Tests of streaming inference, post-processing, known-object filtering, PnP, preprocessing, device."""

from __future__ import annotations

import warnings
from collections import Counter

import numpy as np
import pytest
import torch

from motpose_core import geometry as npg
from motpose_core.catalog import load_catalog
from motpose_core.device import resolve_device
from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose
from motpose_core.model.pnp import apply_pnp, solve_pnp
from motpose_core.model.postprocess import (
    Detection,
    apply_known_objects,
    postprocess,
    suppress_duplicates,
)
from motpose_core.model.preprocess import prepare_image
from motpose_core.model.streaming import StreamingPredictor

W, H, T, N = 64, 48, 3, 5
K_NP = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])
COMPARED = ("pred_logits", "pred_boxes", "pred_keypoints", "pred_rot6d", "pred_R", "pred_t", "embeddings")


def tiny_cfg(**overrides) -> ModelConfig:
    values = dict(backbone="resnet18", d_model=32, nheads=2, enc_layers=1, dec_layers=1, dim_feedforward=64,
                  num_queries=N, image_size=(W, H), window=T, f_train=60.0)
    values.update(overrides)
    return ModelConfig(**values)


@pytest.fixture(scope="module")
def catalog():
    return load_catalog()


def random_model(cfg: ModelConfig) -> MOTPose:
    torch.manual_seed(0)
    model = MOTPose(cfg)
    with torch.no_grad():  # leave the zero / identity start so fusion has a visible effect
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return model.eval()


def frames(count: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(count)]


QS = {"encoder_class_head": True, "query_selection": True, "backbone_stages": 3}
AIDS = {"keypoints_in_box": True, "rotation_from_embedding": True}
READER = {"roi_features": True, "keypoint_reader": True, "keypoints_in_box": True}


@pytest.mark.parametrize("overrides", [{}, {"tefm": False}, {"tofm_keypoints": False}, {"tofm_pose": False},
                                       {"temporal_fusion": False}, QS, AIDS, READER])
def test_streaming_equals_windowed_forward(catalog, overrides):
    model = random_model(tiny_cfg(**overrides))
    stream = StreamingPredictor(model, catalog, precision="fp32")  # as the reference (auto: bf16 here?)
    images = frames(T + 2)
    tensors = torch.stack([prepare_image(im, K_NP, (W, H))[0] for im in images])  # (T+2, 3, H, W)
    K = torch.tensor(K_NP, dtype=torch.float32)
    window = T if model.cfg.temporal_fusion else 1
    for i, image in enumerate(images):
        got = stream.step_raw(image, K_NP)
        first = max(0, i + 1 - window)
        with torch.no_grad():
            ref = model(tensors[first:i + 1][None], K.expand(1, i + 1 - first, 3, 3), aux=False)
        assert stream.frames_in_window == i + 1 - first
        for key in COMPARED:
            assert torch.allclose(got[key], ref[key], atol=1e-5, rtol=1e-5), (i, key)
    if model.cfg.temporal_fusion:  # the fused output really differs from the single-frame one
        single = model(tensors[-1:][None], K.expand(1, 1, 3, 3))
        assert not torch.allclose(got["pred_keypoints"], single["pred_keypoints"], atol=1e-5)
    stream.reset()
    assert stream.frames_in_window == 0
    stream.step_raw(images[0], K_NP)
    assert stream.frames_in_window == 1


@pytest.mark.parametrize("overrides", [{}, {"tefm": False}, {"tofm_keypoints": False}, {"tofm_pose": False},
                                       QS, AIDS, READER])
def test_predict_with_state_equals_frame_state(overrides):
    model = random_model(tiny_cfg(**overrides))
    emb = torch.randn(2, T, N, 32)
    reference = torch.rand(2, T, N, 4) if model.cfg.query_selection else None
    ref = (lambda frames: None) if reference is None else (lambda frames: reference[:, frames])
    offsets = torch.randn(2, T, N, 32, 2) * 0.1 if model.cfg.keypoint_reader else None
    read = (lambda frames: None) if offsets is None else (lambda frames: offsets[:, frames])
    K = torch.tensor(K_NP, dtype=torch.float32).expand(2, 3, 3)
    past = model.frame_state(emb[:, :-1], ref(slice(0, -1)), read(slice(0, -1)))
    with torch.no_grad():
        for p in (None, past):
            out = model.predict(emb[:, -1], p, K, ref(-1), read(-1), with_state=True)
            expected = model.frame_state(emb[:, -1], ref(-1), read(-1))
            state = out["frame_state"]
            assert state.keys() == expected.keys()
            for key, value in expected.items():
                assert torch.allclose(state[key], value, atol=1e-6), key
            plain = model.predict(emb[:, -1], p, K, ref(-1), read(-1))
            for key in COMPARED:
                assert torch.allclose(out[key], plain[key], atol=1e-6), key


def test_step_returns_detections_in_the_callers_pixels(catalog):
    model = random_model(tiny_cfg())
    stream = StreamingPredictor(model, catalog, score_threshold=0.0)
    big = np.repeat(np.repeat(frames(1)[0], 2, axis=0), 2, axis=1)  # (2H, 2W): resized inside
    K_big = npg.scale_intrinsics(K_NP, 2.0, 2.0)
    raw = StreamingPredictor(model, catalog).step_raw(big, K_big)
    dets = stream.step(big, K_big)
    every_query = StreamingPredictor(model, catalog, score_threshold=0.0, duplicate_iou=None).step(big, K_big)
    assert len(every_query) == N and all(isinstance(d, Detection) for d in dets)
    kept = postprocess(raw, (2 * W, 2 * H), score_threshold=0.0)[0]  # duplicates suppressed, as in step
    assert [(d.query, d.obj_id) for d in dets] == [(k.query, k.obj_id) for k in kept]
    assert 1 <= len(dets) < N  # the random model's queries give duplicates
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
    d = dets[0]
    q = d.query
    assert np.allclose(d.keypoints, raw["pred_keypoints"][0, q].numpy() * [2 * W, 2 * H] - 0.5, atol=1e-3)
    assert np.allclose(d.t, raw["pred_t"][0, q].numpy(), atol=1e-6) and d.R.shape == (3, 3)
    assert d.box_xyxy.shape == (4,) and d.keypoints.shape == (32, 2) and 1 <= d.obj_id <= 21
    stream.set_known_objects([5, catalog.names[0]])  # ids or names
    assert {x.obj_id for x in stream.step(big, K_big)} <= {1, 5}
    with pytest.raises(ValueError, match="pose_source"):
        StreamingPredictor(model, catalog, pose_source="magic")


def test_apply_known_objects_filters_classes_and_caps_instances():
    probs = np.zeros((6, 5))  # 4 classes + no-object
    probs[:, 4] = 0.1
    probs[0, [0, 1]] = [0.8, 0.1]  # class 0 (obj 1)
    probs[1, [0, 2]] = [0.7, 0.2]  # class 0, second instance
    probs[2, [0, 2]] = [0.6, 0.3]  # class 0, third: over the cap
    probs[3, [3, 1]] = [0.85, 0.05]  # class 3 not listed -> falls back to class 1
    probs[4, 2] = 0.9  # class 2
    probs[5, 1] = 0.5  # class 1
    keep, labels = apply_known_objects(probs, None)
    assert keep.all() and labels.tolist() == [0, 0, 0, 3, 2, 1]
    keep, labels = apply_known_objects(probs, Counter({1: 2, 2: 1, 3: 1}))
    assert labels.tolist() == [0, 0, 0, 1, 2, 1]
    assert keep.tolist() == [True, True, False, False, True, True]  # class 1: 0.5 beats 0.05
    keep_t, labels_t = apply_known_objects(torch.tensor(probs), Counter({3: 1}))
    assert isinstance(keep_t, torch.Tensor) and keep_t.tolist() == [False, False, False, False, True, False]
    assert (labels_t == 2).all()
    with pytest.raises(ValueError, match="outside"):
        apply_known_objects(probs, Counter({9: 1}))


def test_postprocess_threshold_and_pixels():
    logits = torch.full((1, 3, 3), -10.0)
    logits[0, 0, 1] = 10.0  # query 0: obj 2, confident
    logits[0, 1, 2] = 10.0  # query 1: no object
    logits[0, 2, 0] = 0.0
    logits[0, 2, 2] = 0.0  # query 2: obj 1 at 0.5
    out = {"pred_logits": logits, "pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.4]] * 3]),
           "pred_keypoints": torch.full((1, 3, 32, 2), 0.25), "pred_R": torch.eye(3).expand(1, 3, 3, 3),
           "pred_t": torch.tensor([[[0.0, 0.0, 1.0]] * 3])}
    dets = postprocess(out, (100, 50), score_threshold=0.4)[0]
    assert [(d.obj_id, d.query) for d in dets] == [(2, 0), (1, 2)]
    assert np.allclose(dets[0].box_xyxy, [40, 15, 60, 35]) and np.allclose(dets[0].keypoints, [24.5, 12.0])
    assert postprocess(out, (100, 50), score_threshold=0.4, known=Counter({1: 1}))[0][0].obj_id == 1


def test_suppress_duplicates_keeps_the_best_of_each_overlapping_same_class_group():
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0],  # 0: class 0
                          [0.5, 0.0, 10.5, 10.0],  # 1: class 0, IoU 0.9 with 0, higher score
                          [0.0, 0.0, 10.0, 10.0],  # 2: class 1, the same box as 0: another class
                          [6.0, 0.0, 16.0, 10.0],  # 3: class 0, IoU 0.25 with 0: a second object
                          [0.0, 0.0, 10.0, 10.0]])  # 4: class 1, same box and score as 2
    labels = torch.tensor([0, 0, 1, 0, 1])
    scores = torch.tensor([0.8, 0.9, 0.7, 0.6, 0.7])
    assert suppress_duplicates(boxes, labels, scores).tolist() == [1, 2, 3]  # tie: the lower index
    assert suppress_duplicates(boxes, labels, scores, iou_threshold=0.95).tolist() == [1, 0, 2, 3]
    assert suppress_duplicates(boxes[:0], labels[:0], scores[:0]).tolist() == []


def _outputs(class_probs: list[list[float]], boxes: list[list[float]]) -> dict:
    """Raw outputs of one image whose queries have these class probabilities (last: no object)
    and cxcywh boxes."""
    n = len(boxes)
    return {"pred_logits": torch.tensor(class_probs).log()[None], "pred_boxes": torch.tensor(boxes)[None],
            "pred_keypoints": torch.full((1, n, 32, 2), 0.5), "pred_R": torch.eye(3).expand(1, n, 3, 3),
            "pred_t": torch.tensor([[[0.0, 0.0, 1.0]] * n])}


def test_postprocess_suppresses_duplicates_before_the_known_object_limits():
    probs = [[0.90, 0.05, 0.05],  # query 0: obj 1 at the left
             [0.85, 0.05, 0.10],  # query 1: obj 1 again, nearly the same box: a duplicate
             [0.80, 0.05, 0.15],  # query 2: a second obj 1 at the right
             [0.05, 0.90, 0.05],  # query 3: obj 2, the same box as query 0
             [0.05, 0.85, 0.10]]  # query 4: obj 2 at the right, IoU 0 with query 3
    boxes = [[0.2, 0.5, 0.2, 0.4], [0.21, 0.5, 0.2, 0.4], [0.7, 0.5, 0.2, 0.4], [0.2, 0.5, 0.2, 0.4],
             [0.7, 0.5, 0.2, 0.4]]
    out = _outputs(probs, boxes)
    dets = postprocess(out, (100, 50))[0]
    assert [(d.obj_id, d.query) for d in dets] == [(1, 0), (2, 3), (2, 4), (1, 2)]
    assert len(postprocess(out, (100, 50), duplicate_iou=None)[0]) == 5
    assert len(postprocess(out, (100, 50), duplicate_iou=1.0)[0]) == 5  # 1: no suppression either
    known = postprocess(out, (100, 50), known=Counter({1: 2}))[0]  # the duplicate takes no slot
    assert [(d.obj_id, d.query) for d in known] == [(1, 0), (1, 2)]
    known = postprocess(out, (100, 50), known=Counter({1: 1, 2: 1}))[0]
    assert [(d.obj_id, d.query) for d in known] == [(1, 0), (2, 3)]


def test_pnp_recovers_the_pose_from_exact_keypoints(catalog):
    rng = np.random.default_rng(1)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    for obj_id in (1, 7, 15):
        angle = rng.normal(size=3)
        R = _rodrigues(angle)
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.5, 1.2)])
        kp = npg.project_model(npg.ibb_keypoints(catalog[obj_id].size_m), R, t, K)
        R_est, t_est = solve_pnp(kp, catalog[obj_id].size_m, K)
        assert np.allclose(R_est, R, atol=1e-6) and np.allclose(t_est, t, atol=1e-6)
        det = Detection(obj_id, 0.9, np.eye(3), np.array([0, 0, 1.0]), np.zeros(4), kp, 0)
        (good,) = apply_pnp([det], K, catalog)
        assert good.pose_source == "pnp" and not good.pnp_failed and np.allclose(good.t, t, atol=1e-6)
    bad = Detection(1, 0.9, np.eye(3), np.array([0, 0, 1.0]), np.zeros(4), np.full((32, 2), np.nan), 0)
    (fallback,) = apply_pnp([bad], K, catalog)
    assert fallback.pnp_failed and fallback.pose_source == "regressed"
    assert np.array_equal(fallback.R, np.eye(3))


def _rodrigues(v: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(v)
    k = v / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def test_prepare_image_resizes_and_rescales_K():
    image = np.zeros((96, 128, 3), dtype=np.uint8)
    image[..., 0] = 255
    tensor, K = prepare_image(image, K_NP, (W, H))
    assert tensor.shape == (3, H, W) and tensor.dtype == torch.float32
    assert torch.allclose(tensor[0], torch.ones(H, W)) and tensor[1:].abs().max() == 0
    assert np.allclose(K, npg.scale_intrinsics(K_NP, 0.5, 0.5))
    with pytest.raises(ValueError, match="uint8"):
        prepare_image(image.astype(np.float32), K_NP, (W, H))
    with pytest.raises(ValueError, match="camera matrix"):
        prepare_image(image, np.zeros((3, 3)), (W, H))


def test_device_fallback_warns(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu") and resolve_device(None) == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.warns(UserWarning, match="CUDA is not available"):
        assert resolve_device("cuda") == torch.device("cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resolve_device("cpu")
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("tpu-ish")
