"""tools/research/query_errors.py: the keypoint reader's diagnostic at the true boxes."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from test_model import READER, tiny_cfg

from motpose_core import geometry
from motpose_core.catalog import load_catalog
from motpose_core.model.motpose import MOTPose

RESEARCH = Path(__file__).resolve().parents[1] / "tools" / "research"
SPEC = importlib.util.spec_from_file_location("query_errors", RESEARCH / "query_errors.py")
query_errors = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(query_errors)


def _target(catalog, size: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Two catalogue objects seen by a camera at the model's size, with their IBB keypoints."""
    K = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])
    ids = [catalog.resolve("003_cracker_box"), catalog.resolve("010_potted_meat_can")]
    angles = [(0.4, 0.2), (1.1, -0.5)]
    rotations = [_rot(a, b) for a, b in angles]
    ts = [np.array([-0.05, 0.0, 0.9]), np.array([0.08, 0.03, 1.0])]
    kp = [geometry.project_model(geometry.ibb_keypoints(catalog[i].size_m), R, t, K) / np.asarray(size)
          for i, R, t in zip(ids, rotations, ts, strict=True)]
    boxes = [np.concatenate([(k.min(0) + k.max(0)) / 2, k.max(0) - k.min(0)]) for k in kp]
    return {"labels": torch.tensor([i - 1 for i in ids]), "boxes": torch.tensor(np.stack(boxes)).float(),
            "keypoints": torch.tensor(np.stack(kp)).float(), "R": torch.tensor(np.stack(rotations)).float(),
            "K": torch.tensor(K).float()}


def _rot(a: float, b: float) -> np.ndarray:
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cb, -sb], [0.0, sb, cb]])
    return rz @ rx


def test_a_reader_that_reads_the_truth_scores_zero_and_the_fresh_one_a_collapse():
    catalog = load_catalog()
    model = MOTPose(tiny_cfg(**READER)).eval()
    size = model.cfg.image_size
    target = _target(catalog, size)
    image = torch.rand(3, size[1], size[0])
    fresh = query_errors.reader_rows(model, image, target, catalog, size)  # zero offsets: box centres
    assert fresh.shape == (2, 3) and np.allclose(fresh[:, 1], 0.0)  # every point at the centre
    assert np.all(fresh[:, 0] > 1.0)
    model.read_keypoints = lambda images, boxes: target["keypoints"].clone()  # a perfect reader
    perfect = query_errors.reader_rows(model, image, target, catalog, size)
    assert perfect[:, 0] == pytest.approx([0.0, 0.0], abs=1e-3)
    assert perfect[:, 1] == pytest.approx([1.0, 1.0], abs=1e-4)
    assert np.all(perfect[:, 2] < 1.0)


def test_the_roi_head_rows_score_its_read_at_the_true_boxes_with_its_half_turn():
    catalog = load_catalog()
    model = MOTPose(tiny_cfg(roi_features=True, roi_head=True)).eval()
    size = model.cfg.image_size
    target = _target(catalog, size)
    image = torch.rand(3, size[1], size[0])
    fresh = query_errors.roi_rows(model, image, target)  # zero last layers: the true box, the identity
    assert fresh.shape == (2, 3) and np.allclose(fresh[:, 2], 1.0, atol=1e-5)
    identity_error = np.degrees(np.arccos((np.trace(target["R"].double().numpy(), axis1=1, axis2=2) - 1) / 2))
    assert np.allclose(fresh[:, 0], identity_error, atol=1e-3)
    turn = torch.as_tensor(geometry.HALF_TURNS[1]).float()
    logits = torch.tensor([[0.0, 5.0, 0.0, 0.0], [5.0, 0.0, 0.0, 0.0]])
    read = {"R": target["R"] @ turn, "half_turn": logits, "boxes": target["boxes"]}  # the first turned back
    model.read_roi = lambda images, boxes: read
    rows = query_errors.roi_rows(model, image, target)
    assert rows[0, :2] == pytest.approx([0.0, 0.0], abs=0.05)  # its half turn read right (float32)
    assert rows[1, 0] == pytest.approx(180.0, abs=0.05) and rows[1, 1] == pytest.approx(0.0, abs=0.05)
