"""The MOTPose loss terms on hand-checkable cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from motpose_core import geometry
from motpose_core.catalog import load_catalog
from motpose_core.model.criterion import (
    LossWeights,
    SetCriterion,
    cell_assignment,
    cell_labels,
    cross_ratio_loss,
    half_turn_ploss,
    nearest_half_turn,
    ploss,
    sloss,
    temporal_consistency_loss,
)
from motpose_core.model.matcher import HungarianMatcher
from motpose_core.model.roi_head import centre_targets


def _rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@pytest.fixture(scope="module")
def catalog():
    return load_catalog()


def _projected_ibb(size_m, R, t, K, wh):
    pts = geometry.project_model(geometry.ibb_keypoints(size_m), R, t, K)
    return torch.tensor(pts / np.asarray(wh, dtype=np.float64), dtype=torch.float32)


def test_shapematch_zero_for_symmetric_rotation_ploss_not(catalog):
    bowl = catalog.resolve("024_bowl")  # symmetric in the catalogue: a cylinder proxy, z the axis
    assert catalog[bowl].symmetric
    points = torch.as_tensor(catalog.model_points(bowl, 400), dtype=torch.float32)[None]
    R_gt = _rot_x(0.3)[None]
    R_pred = R_gt @ _rot_z(math.pi / 2)[None]  # rotate about the symmetry axis
    s = sloss(R_pred, R_gt, points)
    p = ploss(R_pred, R_gt, points)
    assert p.item() > 1e-3
    # a sampled surface is symmetric only up to the sampling density: compare to the point spacing
    assert s.item() < 0.02 * p.item()
    # and a rotation that is not a symmetry is penalised by both
    R_bad = R_gt @ _rot_x(math.pi / 2)[None]
    assert sloss(R_bad, R_gt, points).item() > 10 * s.item()


def test_ploss_hand_value():
    points = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    R_pred = _rot_z(math.pi)[None]  # x -> -x, y -> -y: each point moves by 2
    assert ploss(R_pred, torch.eye(3)[None], points).item() == pytest.approx(0.5 * 4.0)
    assert ploss(torch.eye(3)[None], torch.eye(3)[None], points).item() == 0.0


def test_sloss_is_min_over_points():
    points = torch.tensor([[[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]])
    # rotating by pi about z swaps the two points: zero for SLoss, 0.5 * 4 for PLoss
    R_pred = _rot_z(math.pi)[None]
    assert sloss(R_pred, torch.eye(3)[None], points).item() == pytest.approx(0.0, abs=1e-6)
    assert ploss(R_pred, torch.eye(3)[None], points).item() == pytest.approx(2.0)


def test_cross_ratio_zero_for_projected_ibb(catalog):
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    size = catalog[2].size_m
    R = (_rot_x(0.7) @ _rot_z(0.4)).numpy().astype(np.float64)
    kp = _projected_ibb(size, R, np.array([0.05, -0.02, 0.6]), K, (640, 480))
    loss = cross_ratio_loss(kp[None], min_edge=0.0)
    assert loss.item() == pytest.approx(0.0, abs=1e-6)
    # moving the one-third points off their place breaks the cross ratio
    bad = kp.clone()
    bad[8:20] = 0.5 * (bad[8:20] + bad[20:32])
    assert cross_ratio_loss(bad[None], min_edge=0.0).item() > 1e-2


def test_cross_ratio_skips_short_edges():
    kp = torch.rand(1, 32, 2) * 0.01  # every edge shorter than min_edge
    assert cross_ratio_loss(kp, min_edge=0.1).item() == 0.0
    assert cross_ratio_loss(kp, min_edge=0.0).item() > 0.0


def test_temporal_consistency_hand_value():
    emb = torch.zeros(1, 3, 2, 4)
    emb[:, 1] = 1.0  # steps 0 -> 1 and 1 -> 2 each differ by 1 everywhere
    assert temporal_consistency_loss(emb).item() == pytest.approx(1.0)
    assert temporal_consistency_loss(torch.ones(2, 4, 3, 8)).item() == 0.0
    # query selection: slots swap between frames; objects pair by their nearest reference centre
    emb = torch.tensor([[[[0.0], [1.0]], [[1.0], [0.0]]]])  # (B=1, T=2, N=2, d=1): slots swapped
    refs = torch.tensor([[[[0.2, 0.2, 0.1, 0.1], [0.8, 0.8, 0.1, 0.1]],
                          [[0.79, 0.8, 0.1, 0.1], [0.21, 0.2, 0.1, 0.1]]]])
    assert temporal_consistency_loss(emb).item() == pytest.approx(1.0)
    assert temporal_consistency_loss(emb, refs).item() == pytest.approx(0.0)


def _simple_criterion(num_classes=3, weights=None, eos=0.1):
    points = torch.randn(num_classes, 50, 3) * 0.05
    symmetric = torch.zeros(num_classes, dtype=torch.bool)
    return SetCriterion(num_classes, HungarianMatcher(), points, symmetric, weights, eos_coef=eos)


def _perfect_outputs(target, n, num_classes):
    m = len(target["labels"])
    logits = torch.full((1, n, num_classes + 1), -20.0)
    logits[0, :, -1] = 20.0
    logits[0, torch.arange(m), target["labels"]] = 20.0
    logits[0, torch.arange(m), -1] = -20.0
    pad = lambda x, fill: torch.cat([x, fill.expand(n - m, *x.shape[1:])])[None]  # noqa: E731
    return {
        "pred_logits": logits,
        "pred_boxes": pad(target["boxes"], torch.tensor([0.5, 0.5, 0.1, 0.1])),
        "pred_keypoints": pad(target["keypoints"], torch.full((32, 2), 0.5)),
        "pred_R": pad(target["R"], torch.eye(3)),
        "pred_t": pad(target["t"], torch.tensor([0.0, 0.0, 1.0])),
    }


def _target():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    R0 = _rot_x(0.5).numpy().astype(np.float64)
    R1 = _rot_z(1.0).numpy().astype(np.float64)
    wh = (640, 480)
    kp = torch.stack([_projected_ibb(np.array([0.1, 0.08, 0.12]), R0, np.array([0.0, 0.0, 0.7]), K, wh),
                      _projected_ibb(np.array([0.06, 0.06, 0.1]), R1, np.array([0.1, 0.05, 0.8]), K, wh)])
    boxes = torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.7, 0.6, 0.1, 0.1]])
    return {"labels": torch.tensor([2, 0]), "boxes": boxes,
            "keypoints": kp, "R": torch.tensor(np.stack([R0, R1]), dtype=torch.float32),
            "t": torch.tensor([[0.0, 0.0, 0.7], [0.1, 0.05, 0.8]])}


def test_perfect_prediction_has_near_zero_losses():
    crit = _simple_criterion()
    tgt = _target()
    losses = crit(_perfect_outputs(tgt, 5, 3), [tgt])
    for key in ("loss_ce", "loss_bbox", "loss_giou", "loss_kp", "loss_cr", "loss_t", "loss_rot"):
        assert losses[key].item() == pytest.approx(0.0, abs=1e-5), key
    assert losses["class_error"].item() == 0.0


def test_class_error_counts_wrong_matched_classes_and_stays_out_of_the_total():
    crit = _simple_criterion()
    tgt = _target()
    out = _perfect_outputs(tgt, 5, 3)
    right = crit(out, [tgt])
    out["pred_logits"][0, 0, 1] = 30.0  # query 0 (object of class 2) now says class 1
    wrong = crit(out, [tgt])
    assert wrong["class_error"].item() == pytest.approx(50.0)
    assert "class_error_0" not in crit({**out, "aux_outputs": [dict(out)]}, [tgt])
    w = LossWeights()
    total = sum(w.per_term()[k] * v for k, v in wrong.items() if k not in ("loss", "class_error"))
    assert wrong["loss"].item() == pytest.approx(total.item(), rel=1e-6)
    assert wrong["loss"].item() > right["loss"].item()


def test_loss_terms_hand_values():
    crit = _simple_criterion(eos=0.1)
    tgt = _target()
    out = _perfect_outputs(tgt, 4, 3)
    out["pred_boxes"][0, 0] += torch.tensor([0.1, 0.0, 0.0, 0.0])  # L1 0.1 on one of 2 objects
    out["pred_t"][0, 1] += torch.tensor([0.0, 0.3, 0.0])  # squared error 0.09 on one of 2 objects
    out["pred_keypoints"][0, 0] += 0.02  # L1 (x + y) 0.04 per point on one of 2 objects
    out["pred_logits"][0, 3] = 0.0  # an unmatched query with uniform logits
    losses = crit(out, [tgt])
    assert losses["loss_bbox"].item() == pytest.approx(0.1 / 2, abs=1e-6)
    assert losses["loss_t"].item() == pytest.approx(0.09 / 2, abs=1e-6)
    assert losses["loss_kp"].item() == pytest.approx(0.04 / 2, abs=1e-6)
    # class NLL: weighted mean with no-object weight 0.1: only the uniform query costs log(4)
    expected_ce = 0.1 * math.log(4) / (2 * 1.0 + 2 * 0.1)
    assert losses["loss_ce"].item() == pytest.approx(expected_ce, rel=1e-3)
    # giou of a box shifted by half its width: iou 1/3, hull = union
    assert losses["loss_giou"].item() == pytest.approx((1 - 1 / 3) / 2, rel=1e-4)
    w = LossWeights()
    total = (w.cls * losses["loss_ce"] + w.bbox * losses["loss_bbox"] + w.giou * losses["loss_giou"]
             + w.keypoints * losses["loss_kp"] + w.cross_ratio * losses["loss_cr"]
             + w.pose * (losses["loss_t"] + losses["loss_rot"]))
    assert losses["loss"].item() == pytest.approx(total.item(), rel=1e-5)


def test_matching_is_permutation_invariant():
    crit = _simple_criterion()
    tgt = _target()
    out = _perfect_outputs(tgt, 5, 3)
    perm = torch.tensor([3, 0, 4, 1, 2])
    shuffled = {k: v[:, perm] for k, v in out.items()}
    a, b = crit(out, [tgt]), crit(shuffled, [tgt])
    assert b["loss"].item() == pytest.approx(a["loss"].item(), abs=1e-6)


def test_aux_and_temporal_terms_are_weighted():
    crit = _simple_criterion()
    tgt = _target()
    out = _perfect_outputs(tgt, 4, 3)
    aux = {k: v.clone() for k, v in out.items()}
    aux["pred_boxes"][0, 0, 0] += 0.2
    out["aux_outputs"] = [aux]
    out["frame_embeddings"] = torch.zeros(1, 2, 4, 8)
    out["frame_embeddings"][:, 1] = 0.5
    losses = crit(out, [tgt])
    assert losses["loss_bbox_0"].item() == pytest.approx(0.2 / 2, abs=1e-6)
    assert losses["loss_temporal"].item() == pytest.approx(0.25)
    weights = LossWeights()
    expected = 0.1 * losses["loss_temporal"].item()
    for key, value in losses.items():
        if key in ("loss", "loss_temporal", "class_error"):
            continue
        base = key.removesuffix("_0")
        expected += weights.per_term()[base] * value.item()
    assert losses["loss"].item() == pytest.approx(expected, abs=1e-6)
    assert losses["loss"].item() > 5.0 * losses["loss_bbox_0"].item() + 0.1 * losses["loss_temporal"].item()


def test_symmetric_class_uses_shapematch(catalog):
    crit = SetCriterion.from_catalog(catalog, HungarianMatcher(), num_points=300)
    bowl = catalog.resolve("024_bowl")
    can = catalog.resolve("002_master_chef_can")  # a cylinder proxy too, but not symmetric in the catalogue
    R_gt = torch.eye(3)
    R_pred = _rot_z(math.pi / 2)
    for obj_id, symmetric in ((bowl, True), (can, False)):
        tgt = {"labels": torch.tensor([obj_id - 1]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.2]]),
               "R": R_gt[None], "t": torch.tensor([[0.0, 0.0, 1.0]])}
        logits = torch.full((1, 2, 22), -10.0)
        logits[0, 0, obj_id - 1] = 10.0
        logits[0, 1, -1] = 10.0
        boxes = torch.tensor([[[0.5, 0.5, 0.2, 0.2], [0.2, 0.2, 0.1, 0.1]]])
        out = {"pred_logits": logits, "pred_boxes": boxes,
               "pred_R": torch.stack([R_pred, R_gt])[None], "pred_t": torch.tensor([[[0.0, 0.0, 1.0]] * 2])}
        rot = crit(out, [tgt])["loss_rot"].item()
        assert (rot < 5e-5) == symmetric, (obj_id, rot)


def test_half_turn_ploss_is_ploss_to_the_nearest_half_turn_of_the_truth():
    points = torch.randn(2, 60, 3) * 0.05
    R_gt = torch.stack([_rot_x(0.5), _rot_z(1.0)])
    for turn in geometry.HALF_TURNS:
        turned = R_gt @ torch.as_tensor(turn, dtype=torch.float32)
        assert torch.allclose(half_turn_ploss(turned, R_gt, points), torch.zeros(2), atol=1e-7)
    near = R_gt @ _rot_z(0.2)  # nearest to the truth itself: the same as PLoss
    assert torch.allclose(half_turn_ploss(near, R_gt, points), ploss(near, R_gt, points))
    between = R_gt @ _rot_x(math.pi / 2)  # a quarter turn: as far from two of the turns
    assert bool((half_turn_ploss(between, R_gt, points) > 1e-4).all())


def test_rotation_half_turns_forgives_a_half_turn_of_a_non_symmetric_object(catalog):
    can = catalog.resolve("002_master_chef_can")
    tgt = {"labels": torch.tensor([can - 1]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.2]]),
           "R": torch.eye(3)[None], "t": torch.tensor([[0.0, 0.0, 1.0]])}
    logits = torch.full((1, 1, 22), -10.0)
    logits[0, 0, can - 1] = 10.0
    half_turn = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))
    out = {"pred_logits": logits, "pred_boxes": tgt["boxes"][None], "pred_R": half_turn[None, None],
           "pred_t": tgt["t"][None]}
    losses = {flag: SetCriterion.from_catalog(catalog, HungarianMatcher(), num_points=300,
                                              rotation_half_turns=flag)(out, [tgt])["loss_rot"].item()
              for flag in (False, True)}
    assert losses[False] > 1e-3 and losses[True] < 1e-7


def test_the_half_turn_loss_trains_the_logits_to_the_turn_that_takes_the_rotation_to_the_truth(catalog):
    R_gt = torch.stack([_rot_x(0.5), _rot_z(1.0), _rot_x(-0.3)])
    turns = torch.as_tensor(geometry.HALF_TURNS, dtype=torch.float32)
    R = R_gt @ turns[[1, 3, 0]] @ _rot_z(0.1)  # near a turn of the truth, a little off
    assert nearest_half_turn(R, R_gt).tolist() == [1, 3, 0]
    box, can = catalog.resolve("003_cracker_box"), catalog.resolve("024_bowl")
    assert catalog[can].symmetric and not catalog[box].symmetric
    tgt = {"labels": torch.tensor([box - 1, box - 1, can - 1]), "R": R_gt,
           "t": torch.tensor([[0.0, 0.0, 1.0]] * 3),
           "boxes": torch.tensor([[0.2, 0.5, 0.1, 0.1], [0.5, 0.5, 0.1, 0.1], [0.8, 0.5, 0.1, 0.1]])}
    logits = torch.full((1, 3, 22), -10.0)
    logits[0, torch.arange(3), tgt["labels"]] = 10.0
    out = {"pred_logits": logits, "pred_boxes": tgt["boxes"][None], "pred_R": R[None],
           "pred_t": tgt["t"][None]}
    crit = SetCriterion.from_catalog(catalog, HungarianMatcher(), LossWeights(half_turn=1.0),
                                     num_points=100, rotation_half_turns=True)
    assert "loss_half_turn" not in crit(out, [tgt])

    def loss(classes: list[int]) -> float:
        half_turn = torch.full((1, 3, 4), -8.0)
        half_turn[0, torch.arange(3), torch.tensor(classes)] = 8.0
        return crit({**out, "pred_half_turn": half_turn}, [tgt])["loss_half_turn"].item()

    assert loss([1, 3, 0]) < 1e-3  # the bowl is symmetric: its class is the identity
    assert loss([1, 3, 2]) > 5.0 and loss([0, 3, 0]) > 5.0
    half_turn = torch.zeros(1, 3, 4, requires_grad=True)
    R_leaf = R[None].clone().requires_grad_()
    losses = crit({**out, "pred_R": R_leaf, "pred_half_turn": half_turn}, [tgt])
    losses["loss_half_turn"].backward()
    assert half_turn.grad.abs().sum() > 0 and R_leaf.grad is None  # the turn is a class of the rotation read


def test_the_roi_head_losses_compare_its_read_at_the_true_boxes_with_those_objects(catalog):
    box, bowl = catalog.resolve("003_cracker_box"), catalog.resolve("024_bowl")
    R_gt = torch.stack([_rot_x(0.5), _rot_z(1.0)])
    boxes = torch.tensor([[0.3, 0.5, 0.2, 0.1], [0.6, 0.4, 0.1, 0.3]])
    targets = [{"labels": torch.tensor([box - 1]), "boxes": boxes[:1], "R": R_gt[:1]},
               {"labels": torch.tensor([bowl - 1]), "boxes": boxes[1:], "R": R_gt[1:]}]
    crit = SetCriterion.from_catalog(catalog, HungarianMatcher(), num_points=200)
    turn = torch.as_tensor(geometry.HALF_TURNS[2], dtype=torch.float32)
    half_turn = torch.full((2, 4), -9.0)
    half_turn[0, 2], half_turn[1, 0] = 9.0, 9.0  # the box turned by the third turn; the bowl unturned
    read = {"boxes": boxes.clone(), "R": torch.stack([R_gt[0] @ turn, R_gt[1] @ _rot_z(0.7)]),
            "half_turn": half_turn}
    losses = crit.roi_losses(read, targets)
    assert set(losses) == {"loss_roi_bbox", "loss_roi_giou", "loss_roi_rot", "loss_roi_half_turn"}
    for key in ("loss_roi_bbox", "loss_roi_giou", "loss_roi_half_turn"):
        assert losses[key].item() < 1e-3, key
    bowl_points = crit.model_points[bowl - 1][None]
    expected = sloss(read["R"][1:], R_gt[1:], bowl_points).item() / 2  # the bowl by the ShapeMatch-loss
    assert losses["loss_roi_rot"].item() == pytest.approx(expected, rel=1e-4)
    off = crit.roi_losses({**read, "boxes": boxes + torch.tensor([0.05, 0.0, 0.0, 0.0]),
                           "half_turn": half_turn.roll(1, dims=1)}, targets)
    assert off["loss_roi_bbox"].item() == pytest.approx(0.05, rel=1e-4) and off["loss_roi_giou"] > 0.1
    assert off["loss_roi_half_turn"] > 5.0
    with pytest.raises(ValueError, match="teacher_roi boxes"):
        crit.roi_losses({**read, "boxes": boxes[:1]}, targets)
    # Each image's boxes read twice (the model's roi_head_copies): the same mean per read.
    twice = {key: torch.cat([v[:1], v[:1], v[1:], v[1:]]) for key, v in read.items()}
    again = crit.roi_losses({**twice, "copies": 2}, targets)
    for key, value in losses.items():
        assert again[key].item() == pytest.approx(value.item(), rel=1e-4, abs=1e-7), key
    # The Frobenius loss: the box's read is a half turn of the truth (0); the bowl's is 0.7 rad off about
    # z, whose nearest half turn is the identity: 2 (3 - trace) = 4 (1 - cos 0.7), over 2 objects.
    frobenius = SetCriterion.from_catalog(catalog, HungarianMatcher(), num_points=9, roi_rotation="frobenius")
    expected = 4.0 * (1.0 - math.cos(0.7)) / 2
    assert frobenius.roi_losses(read, targets)["loss_roi_rot"].item() == pytest.approx(expected, rel=1e-4)
    # The centre read: zero where it points at the true translation's projection from the read's box.
    K = torch.tensor([[300.0, 0.0, 79.5], [0.0, 300.0, 59.5], [0.0, 0.0, 1.0]])
    t_gt = torch.tensor([[0.05, 0.0, 0.7], [-0.1, 0.05, 0.9]])
    placed = [{**target, "t": t_gt[i:i + 1], "K": K} for i, target in enumerate(targets)]
    centre = centre_targets(boxes, t_gt, K.expand(2, 3, 3), (160, 120))
    sized = SetCriterion.from_catalog(catalog, HungarianMatcher(), num_points=9, image_size=(160, 120))
    assert sized.roi_losses({**read, "centre": centre}, placed)["loss_roi_trans"].item() < 1e-5
    off = sized.roi_losses({**read, "centre": centre + torch.tensor([0.1, -0.2])}, placed)
    assert off["loss_roi_trans"].item() == pytest.approx(0.3, rel=1e-4)  # L1 0.1 + 0.2 per object
    with pytest.raises(ValueError, match="needs image_size"):
        crit.roi_losses({**read, "centre": centre}, placed)
    # The depth read: the L1 of the log depth (a relative error), summed over the reads / objects.
    depth = t_gt[:, 2] * torch.tensor([1.1, 0.8])
    deep = sized.roi_losses({**read, "centre": centre, "log_depth": depth.log(), "depth": depth}, placed)
    expected = (math.log(1.1) + abs(math.log(0.8))) / 2
    assert deep["loss_roi_depth"].item() == pytest.approx(expected, rel=1e-4)
    assert deep["loss_roi_trans"].item() < 1e-5 and "loss_roi_depth" not in off
    with pytest.raises(ValueError, match="depth in metres"):
        sized.roi_losses({**read, "centre": centre, "log_depth": depth.log()}, placed)
    # The class read: the cross-entropy to the true class, per object.
    labels = torch.cat([t["labels"] for t in targets])
    logits = torch.zeros(2, catalog.num_classes)
    logits[0, labels[0]] = 5.0  # the first read right and sure, the second uniform
    classed = crit.roi_losses({**read, "class_logits": logits}, targets)["loss_roi_cls"].item()
    first = -torch.log_softmax(logits[0], -1)[labels[0]].item()
    assert classed == pytest.approx((first + math.log(catalog.num_classes)) / 2, rel=1e-4)
    assert "loss_roi_cls" not in losses
    with pytest.raises(ValueError, match="roi_rotation must be one of"):
        SetCriterion.from_catalog(catalog, HungarianMatcher(), num_points=20, roi_rotation="l1")
    total = SetCriterion.from_catalog(catalog, HungarianMatcher(), LossWeights(roi_rot=3.0), num_points=200)
    outputs = {"pred_logits": torch.zeros(2, 1, 22), "pred_boxes": torch.full((2, 1, 4), 0.5),
               "teacher_roi": read}
    assert total(outputs, targets_per_image(targets))["loss_roi_rot"].item() == pytest.approx(
        losses["loss_roi_rot"].item(), rel=1e-4)


def targets_per_image(targets: list[dict]) -> list[dict]:
    """Targets with the keys every criterion term reads (keypoints and translations filled in)."""
    return [{**t, "keypoints": torch.full((len(t["labels"]), 32, 2), 0.5),
             "t": torch.zeros(len(t["labels"]), 3)} for t in targets]


def test_losses_backpropagate():
    crit = _simple_criterion()
    tgt = _target()
    out = _perfect_outputs(tgt, 4, 3)
    params = {k: (v + 0.05 * torch.randn_like(v)).requires_grad_() for k, v in out.items()}
    loss = crit(params, [tgt])["loss"]
    loss.backward()
    for k, v in params.items():
        assert v.grad is not None and torch.isfinite(v.grad).all(), k
    assert loss.item() > 0


def test_all_frames_terms_are_the_mean_over_the_supervised_frames():
    crit = _simple_criterion()
    tgt = _target()
    last = _perfect_outputs(tgt, 4, 3)
    earlier = _perfect_outputs(tgt, 4, 3)
    earlier["pred_boxes"][0, 0, 0] += 0.2  # L1 0.2 on one of 2 objects in the earlier frame only
    last["frame_outputs"] = [earlier]
    losses = crit(last, [tgt], [[tgt]])
    assert losses["loss_bbox"].item() == pytest.approx((0.2 / 2 + 0.0) / 2, abs=1e-6)
    with pytest.raises(ValueError, match="frame_targets"):
        crit(last, [tgt])


def test_cell_labels_take_the_smallest_box_around_each_cell_centre():
    boxes = torch.tensor([[0.25, 0.25, 0.5, 0.5], [0.3, 0.3, 0.2, 0.2]])  # cxcywh; 2nd inside the 1st
    grid = cell_labels(boxes, torch.tensor([3, 7]), 4, 4, 21)  # cell centres at 1/8, 3/8, 5/8, 7/8
    expected = torch.full((4, 4), 21)
    expected[:2, :2] = 3
    expected[1, 1] = 7
    assert torch.equal(grid, expected)
    assert torch.equal(cell_labels(torch.zeros(0, 4), torch.zeros(0, dtype=torch.int64), 2, 3, 21),
                       torch.full((2, 3), 21))


def test_encoder_class_loss_supervises_the_cells_of_the_supervised_frames():
    """loss_enc_cls: NLL of every encoder cell against cell_labels of its frame's targets, the
    no-object class weighted eos_coef; weighted by enc_cls in the total (0 by default)."""
    tgt = _target()
    outputs = _perfect_outputs(tgt, 4, 3)
    labels = cell_labels(tgt["boxes"], tgt["labels"], 6, 8, 3)
    enc = torch.zeros(1, 2, 6, 8, 4)  # (B, T, h, w, C+1): uniform logits for frame 0
    enc[0, 1] = torch.nn.functional.one_hot(labels, 4).float() * 30.0  # frame 1 right everywhere
    outputs["enc_logits"] = enc.clone().requires_grad_()
    crit = _simple_criterion()
    losses = crit(outputs, [tgt])  # only the last frame is supervised
    assert losses["loss_enc_cls"].item() == pytest.approx(0.0, abs=1e-6)
    assert losses["loss"].item() == pytest.approx(crit(_perfect_outputs(tgt, 4, 3), [tgt])["loss"].item(),
                                                  abs=1e-6)  # weight 0: not in the total
    outputs["frame_outputs"] = [_perfect_outputs(tgt, 4, 3)]
    weighted = _simple_criterion(weights=LossWeights(enc_cls=2.0))
    both = weighted(outputs, [tgt], [[tgt]])
    # frame 0 uniform over 4 classes (log 4 per cell), frame 1 right (0), same labels in both frames:
    # the class-weighted mean over the cells of both frames is log 4 / 2
    assert both["loss_enc_cls"].item() == pytest.approx(math.log(4) / 2, rel=1e-5)
    assert (labels == 3).any() and (labels != 3).any()
    plain = weighted({k: v for k, v in outputs.items() if k != "enc_logits"}, [tgt], [[tgt]])
    assert both["loss"].item() == pytest.approx(plain["loss"].item() + math.log(4), rel=1e-5)
    both["loss"].backward()
    assert outputs["enc_logits"].grad[0, 0].abs().sum() > 0


def test_cell_assignment_indexes_the_smallest_box_and_marks_uncovered_cells():
    boxes = torch.tensor([[0.25, 0.25, 0.5, 0.5], [0.3, 0.3, 0.2, 0.2]])
    index = cell_assignment(boxes, 4, 4)
    expected = torch.full((4, 4), -1)
    expected[:2, :2] = 0
    expected[1, 1] = 1
    assert torch.equal(index, expected)
    assert torch.equal(cell_assignment(torch.zeros(0, 4), 2, 3), torch.full((2, 3), -1))


def test_encoder_box_loss_trains_covered_cells_towards_their_box():
    """loss_enc_bbox / loss_enc_giou: L1 (summed over cxcywh) and 1 - GIoU of the covered cells'
    proposals against their cell_assignment box, averaged over the covered cells; uncovered cells
    do not count; weighted by enc_bbox / enc_giou (0 by default)."""
    tgt = _target()
    h, w = 6, 8
    index = cell_assignment(tgt["boxes"], h, w)
    covered = index >= 0
    enc = torch.full((1, 1, h, w, 4), 0.5)
    enc[0, 0][covered] = tgt["boxes"][index[covered]]
    outputs = _perfect_outputs(tgt, 4, 3)
    outputs["enc_boxes"] = enc.clone()
    losses = _simple_criterion()(outputs, [tgt])
    assert losses["loss_enc_bbox"].item() == pytest.approx(0.0, abs=1e-6)
    assert losses["loss_enc_giou"].item() == pytest.approx(0.0, abs=1e-6)
    shifted = enc.clone()
    shifted[0, 0][covered] += torch.tensor([0.02, 0.0, 0.0, 0.0])
    shifted[0, 0][~covered] = 0.9  # far off, but no box covers these cells
    outputs["enc_boxes"] = shifted.requires_grad_()
    weighted = _simple_criterion(weights=LossWeights(enc_bbox=5.0, enc_giou=2.0))
    losses = weighted(outputs, [tgt])
    assert losses["loss_enc_bbox"].item() == pytest.approx(0.02, rel=1e-4)
    assert 0.0 < losses["loss_enc_giou"].item() < 0.3
    plain = weighted({k: v for k, v in outputs.items() if k != "enc_boxes"}, [tgt])
    extra = 5.0 * losses["loss_enc_bbox"].item() + 2.0 * losses["loss_enc_giou"].item()
    assert losses["loss"].item() == pytest.approx(plain["loss"].item() + extra, rel=1e-5)
    losses["loss"].backward()
    assert outputs["enc_boxes"].grad[0, 0][covered].abs().sum() > 0
    assert outputs["enc_boxes"].grad[0, 0][~covered].abs().sum() == 0
    empty = {key: value[:0] for key, value in tgt.items()}
    none = _simple_criterion()({**_perfect_outputs(tgt, 4, 3), "enc_boxes": enc}, [empty])
    assert none["loss_enc_bbox"].item() == 0.0 and none["loss_enc_giou"].item() == 0.0


def test_reader_loss_compares_the_teacher_keypoints_with_every_true_object_in_order():
    tgt = _target()
    crit = _simple_criterion(weights=LossWeights(reader_kp=3.0))
    out = _perfect_outputs(tgt, 4, 3)
    out2 = {k: torch.cat([v, v]) for k, v in out.items()}
    plain = crit(out2, [tgt, tgt])
    assert "loss_reader_kp" not in plain
    teacher = torch.cat([tgt["keypoints"], tgt["keypoints"]]).clone()  # two images of the same two objects
    teacher[3] += 0.05  # L1 (x + y) 0.1 per point on the last of 4 objects
    losses = crit({**out2, "teacher_keypoints": teacher}, [tgt, tgt])
    assert losses["loss_reader_kp"].item() == pytest.approx(0.1 / 4, abs=1e-6)
    assert losses["loss"].item() == pytest.approx(plain["loss"].item() + 3.0 * 0.1 / 4, abs=1e-5)
    with pytest.raises(ValueError, match="teacher_keypoints"):
        crit({**out2, "teacher_keypoints": teacher[:3]}, [tgt, tgt])
