"""tools/research/keypoint_probe.py: a fresh keypoint MLP fitted on frozen embeddings, and the
keypoint L1, spread and PnP rotation it is judged by."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from motpose_core import geometry
from motpose_core.catalog import load_catalog
from motpose_core.data.dataset import normalise_points
from motpose_core.model.heads import NUM_KEYPOINTS, DetectionHeads

SPEC = importlib.util.spec_from_file_location(
    "keypoint_probe", Path(__file__).resolve().parents[1] / "tools" / "research" / "keypoint_probe.py")
keypoint_probe = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(keypoint_probe)

W, H = 320, 240
K = np.array([[900.0, 0.0, 159.5], [0.0, 900.0, 119.5], [0.0, 0.0, 1.0]])


def _objects(count: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Objects of catalogue id 2 at random rotations 1 m away: their true IBB keypoints, boxes around
    them, and 16-D "embeddings" that are a fixed linear function of the rotation."""
    rng = np.random.default_rng(seed)
    size = load_catalog()[2].size_m
    rotations, keypoints, boxes = [], [], []
    for _ in range(count):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        R = q * np.sign(np.diag(r))
        R = R if np.linalg.det(R) > 0 else -R
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 1.0])
        kp = normalise_points(geometry.project_model(geometry.ibb_keypoints(size), R, t, K), (W, H))
        lo, hi = kp.min(0), kp.max(0)
        rotations.append(R)
        keypoints.append(kp)
        boxes.append(np.concatenate([(lo + hi) / 2, hi - lo]))
    R = torch.tensor(np.array(rotations), dtype=torch.float32)
    mix = torch.from_numpy(np.random.default_rng(99).normal(size=(9, 16))).float()
    return {"emb": R.flatten(1) @ mix, "boxes": torch.tensor(np.array(boxes), dtype=torch.float32),
            "keypoints_gt": torch.tensor(np.array(keypoints), dtype=torch.float32),
            "K": torch.tensor(K, dtype=torch.float32).expand(count, 3, 3), "R_gt": R,
            "size": torch.tensor(size, dtype=torch.float32).expand(count, 3)}


def test_true_keypoints_give_the_true_rotation_and_collapsed_ones_none():
    objects = _objects(6)
    exact = keypoint_probe.summary(objects["keypoints_gt"], objects, (W, H))
    assert exact["keypoint_l1"] == pytest.approx(0.0, abs=1e-7)
    assert exact["spread_ratio"] == pytest.approx(1.0, abs=1e-6)
    assert exact["rotation_deg_modulo_half_turns"] < 0.5
    assert exact["rotation_under_30_deg"] == 1.0
    collapsed = objects["boxes"][:, None, :2].expand(-1, NUM_KEYPOINTS, 2)
    worst = keypoint_probe.summary(collapsed, objects, (W, H))
    assert worst["spread_ratio"] == 0.0
    assert worst["keypoint_l1"] > 0.01
    assert worst["rotation_deg_modulo_half_turns"] > 30.0


def test_the_probe_learns_keypoints_its_embeddings_hold_and_leaves_the_heads_alone():
    torch.manual_seed(0)
    heads = DetectionHeads(16, 21, keypoints_in_box=True)
    before = {k: v.clone() for k, v in heads.state_dict().items()}
    objects = _objects(40)
    untrained = keypoint_probe.keypoint_l1(keypoint_probe.probe_keypoints(heads, objects).detach(),
                                           objects["keypoints_gt"])
    probe = keypoint_probe.fit_probe(heads, objects, steps=400, lr=3e-3)
    with torch.no_grad():
        fitted = keypoint_probe.probe_keypoints(probe, objects)
    assert keypoint_probe.keypoint_l1(fitted, objects["keypoints_gt"]) < 0.3 * untrained
    assert all(torch.equal(v, heads.state_dict()[k]) for k, v in before.items())
    changed = {k for k, v in probe.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("keypoint_embed.") for k in changed)


def test_collect_pairs_every_visible_object_with_its_query(fitted_toy):
    windows = fitted_toy.data  # the windows the tiny model was fitted to
    objects = keypoint_probe.collect(fitted_toy.model, windows.items, load_catalog())
    truth = [targets[-1] for _, targets in windows.items]
    count = sum(len(t["labels"]) for t in truth)
    assert objects["emb"].shape == (count, fitted_toy.cfg.model.d_model)
    assert objects["keypoints"].shape == objects["keypoints_gt"].shape == (count, NUM_KEYPOINTS, 2)
    assert torch.equal(objects["keypoints_gt"], torch.cat([t["keypoints"] for t in truth]))
    report = keypoint_probe.evaluate(fitted_toy.model, fitted_toy.model.heads, objects)
    assert report["objects"] == count
    # the fitted model's keypoints, paired with their own objects, beat the collapsed guess
    assert report["checkpoint"]["keypoint_l1"] < 0.5 * report["collapsed"]["keypoint_l1"]
