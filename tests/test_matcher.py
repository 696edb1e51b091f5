"""Hungarian matcher and the box helpers it uses."""

from __future__ import annotations

import pytest
import torch

from motpose_core.model.matcher import (
    HungarianMatcher,
    box_cxcywh_to_xyxy,
    box_iou,
    generalized_box_iou,
)


def _logits_for(labels: torch.Tensor, num_classes: int, n: int) -> torch.Tensor:
    logits = torch.full((n, num_classes + 1), -5.0)
    logits[:, -1] = 5.0
    logits[torch.arange(len(labels)), labels] = 5.0
    logits[torch.arange(len(labels)), -1] = -5.0
    return logits


def test_giou_hand_values():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[1.0, 1.0, 3.0, 3.0], [0.0, 0.0, 2.0, 2.0], [3.0, 0.0, 4.0, 1.0]])
    iou, _ = box_iou(a, b)
    assert torch.allclose(iou, torch.tensor([[1 / 7, 1.0, 0.0]]))
    giou = generalized_box_iou(a, b)
    # overlap case: hull 9, union 7 -> 1/7 - 2/9; disjoint: hull 8, union 5 -> 0 - 3/8
    assert torch.allclose(giou, torch.tensor([[1 / 7 - 2 / 9, 1.0, -3 / 8]]))


def test_cxcywh_to_xyxy():
    box = torch.tensor([[0.5, 0.4, 0.2, 0.1]])
    assert torch.allclose(box_cxcywh_to_xyxy(box), torch.tensor([[0.4, 0.35, 0.6, 0.45]]))


def test_matcher_recovers_a_permutation():
    torch.manual_seed(1)
    num_classes, n, m = 5, 8, 4
    labels = torch.tensor([0, 3, 3, 1])
    boxes = torch.tensor([[0.2, 0.2, 0.1, 0.1], [0.7, 0.3, 0.2, 0.2],
                          [0.4, 0.8, 0.15, 0.1], [0.5, 0.5, 0.3, 0.3]])
    perm = torch.tensor([5, 2, 7, 0])  # prediction slot of target j
    pred_logits = torch.full((n, num_classes + 1), -5.0)
    pred_logits[:, -1] = 5.0
    pred_boxes = torch.rand(n, 4) * 0.1 + 0.05
    for j in range(m):
        pred_logits[perm[j]] = _logits_for(labels[j : j + 1], num_classes, 1)[0]
        pred_boxes[perm[j]] = boxes[j] + 0.01
    matcher = HungarianMatcher()
    (rows, cols), = matcher({"pred_logits": pred_logits[None], "pred_boxes": pred_boxes[None]},
                            [{"labels": labels, "boxes": boxes}])
    assert len(rows) == m
    assert {int(r): int(c) for r, c in zip(rows, cols, strict=True)} == {int(perm[j]): j for j in range(m)}


def test_matcher_uses_class_to_break_box_ties():
    # two targets with the same box and different classes: the class decides
    labels = torch.tensor([1, 2])
    boxes = torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.5, 0.5, 0.2, 0.2]])
    logits = torch.full((2, 4), -5.0)
    logits[0, 2] = 5.0
    logits[1, 1] = 5.0
    (rows, cols), = HungarianMatcher()({"pred_logits": logits[None], "pred_boxes": boxes[None]},
                                       [{"labels": labels, "boxes": boxes}])
    assert dict(zip(rows.tolist(), cols.tolist(), strict=True)) == {0: 1, 1: 0}


def test_matcher_cost_weights():
    logits = torch.zeros(1, 3)  # p = 1/3 for every class
    boxes = torch.tensor([[0.5, 0.5, 0.2, 0.2]])
    tgt = torch.tensor([[0.6, 0.5, 0.2, 0.2]])
    cost = HungarianMatcher(1.0, 5.0, 2.0).cost_matrix(logits, boxes, torch.tensor([0]), tgt)
    giou = generalized_box_iou(box_cxcywh_to_xyxy(boxes), box_cxcywh_to_xyxy(tgt))
    assert cost.item() == pytest.approx(-1 / 3 + 5 * 0.1 - 2 * giou.item(), abs=1e-6)


def test_matcher_empty_targets_and_batches():
    out = {"pred_logits": torch.zeros(2, 3, 4), "pred_boxes": torch.full((2, 3, 4), 0.5)}
    tgts = [{"labels": torch.zeros(0, dtype=torch.int64), "boxes": torch.zeros(0, 4)},
            {"labels": torch.tensor([2]), "boxes": torch.tensor([[0.5, 0.5, 0.5, 0.5]])}]
    res = HungarianMatcher()(out, tgts)
    assert len(res[0][0]) == 0 and len(res[1][0]) == 1


def test_matcher_rejects_nan():
    out = {"pred_logits": torch.zeros(1, 2, 3), "pred_boxes": torch.full((1, 2, 4), float("nan"))}
    with pytest.raises(FloatingPointError):
        tgt = [{"labels": torch.tensor([0]), "boxes": torch.tensor([[0.5, 0.5, 0.1, 0.1]])}]
        HungarianMatcher()(out, tgt)
