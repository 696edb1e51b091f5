"""COCO box AP / AR through pycocotools, built in memory."""

from __future__ import annotations

import numpy as np
import pytest

from motpose_core.eval.coco import CocoAccumulator

GT_BOXES = np.array([[10, 10, 110, 110], [200, 50, 260, 170], [300, 300, 400, 350]], dtype=float)
GT_IDS = [1, 2, 1]


def _accumulate(det_boxes: np.ndarray, det_ids=GT_IDS, scores=(0.9, 0.8, 0.7), frames: int = 2) -> dict:
    acc = CocoAccumulator()
    for _ in range(frames):
        acc.add_frame(640, 480, GT_IDS, GT_BOXES, list(det_ids), det_boxes, list(scores))
    return acc.compute()


def test_perfect_boxes_give_ap_one(capsys):
    result = _accumulate(GT_BOXES)
    assert result == pytest.approx({"AP": 1.0, "AP50": 1.0, "AP75": 1.0, "AR": 1.0})
    assert capsys.readouterr().out == ""  # pycocotools' prints are silenced


def test_shifted_boxes_score_lower():
    shifted = GT_BOXES + np.array([15, 0, 15, 0])  # IoU about 0.74 for the first box
    result = _accumulate(shifted)
    assert result["AP"] < 0.8
    assert result["AP50"] == pytest.approx(1.0)
    assert result["AR"] < 1.0
    far = _accumulate(GT_BOXES + 500.0)
    assert far["AP"] == pytest.approx(0.0) and far["AR"] == pytest.approx(0.0)


def test_wrong_class_and_missed_boxes_lower_recall():
    result = _accumulate(GT_BOXES[:2], det_ids=[1, 3], scores=(0.9, 0.8))
    assert result["AR"] < 0.5 + 1e-9
    assert 0.0 < result["AP"] < 1.0


def test_empty_inputs():
    acc = CocoAccumulator()
    acc.add_frame(640, 480, [1], GT_BOXES[:1], [], np.zeros((0, 4)), [])
    assert acc.compute() == {"AP": 0.0, "AP50": 0.0, "AP75": 0.0, "AR": 0.0}
    none = CocoAccumulator()
    none.add_frame(640, 480, [], np.zeros((0, 4)), [1], GT_BOXES[:1], [0.9])
    assert none.compute() == {"AP": None, "AP50": None, "AP75": None, "AR": None}
