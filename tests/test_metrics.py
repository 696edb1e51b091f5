"""Pose metrics (ADD, ADD-S, ADD(-S)) and the VOCap AUC against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motpose_core.catalog import load_catalog
from motpose_core.eval.metrics import accuracy_curve, add, add_s_or_add, adds, vocap_auc
from motpose_core.eval.rotation import (
    rotation_error_deg,
    rotation_error_modulo_half_turns_deg,
    rotation_spread_deg,
    rotation_summary,
)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ring_points(radius: float = 0.05, steps: int = 36, heights: tuple[float, ...] = (-0.02, 0.0, 0.02)):
    """Points on a cylinder about z, at regular angles: symmetric under rotations by 360/steps deg."""
    ang = np.arange(steps) * 2 * np.pi / steps
    return np.concatenate([np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(steps, h)], 1)
                           for h in heights])


def _vocap_reference(errors, max_threshold=0.1):
    """A literal transcription of PoseCNN's YCB-Video evaluation (compute_auc + VOCap), for comparison."""
    rec = np.array(errors, dtype=np.float64)
    rec[rec > max_threshold] = np.inf
    rec = np.sort(rec)
    n = len(rec)
    prec = np.cumsum(np.ones(n)) / n
    index = np.isfinite(rec)
    rec, prec = rec[index], prec[index]
    if len(rec) == 0:
        return 0.0
    mrec = np.array([0.0, *rec, max_threshold])
    mpre = np.array([0.0, *prec, prec[-1]])
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    i = np.where(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold * 100)


def test_identity_pose_gives_zero_errors():
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 0.05
    R, t = _rot_z(0.3), np.array([0.1, -0.2, 1.0])
    assert add(pts, R, t, R, t) == pytest.approx(0.0, abs=1e-12)
    assert adds(pts, R, t, R, t) == pytest.approx(0.0, abs=1e-12)


def test_known_translation_offset():
    pts = np.random.default_rng(1).normal(size=(100, 3)) * 0.05
    R, t = np.eye(3), np.array([0.0, 0.0, 1.0])
    offset = np.array([0.03, 0.0, 0.04])  # |offset| = 5 cm
    assert add(pts, R, t + offset, R, t) == pytest.approx(0.05)
    assert adds(pts, R, t + offset, R, t) <= 0.05 + 1e-12


def test_known_rotation_offset_on_two_points():
    pts = np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]])
    # 90 degrees about z: each point moves sqrt(2) * 0.1; as a set, the nearest point is just as far
    assert add(pts, _rot_z(np.pi / 2), np.zeros(3), np.eye(3), np.zeros(3)) == pytest.approx(np.sqrt(2) * 0.1)
    # 180 degrees swaps the two points: ADD = 0.2, ADD-S = 0
    assert add(pts, _rot_z(np.pi), np.zeros(3), np.eye(3), np.zeros(3)) == pytest.approx(0.2)
    assert adds(pts, _rot_z(np.pi), np.zeros(3), np.eye(3), np.zeros(3)) == pytest.approx(0.0, abs=1e-12)


def test_symmetric_object_rotated_about_its_axis():
    pts = _ring_points()
    R_gt, t = np.eye(3), np.array([0.0, 0.0, 0.8])
    R_est = _rot_z(np.deg2rad(90.0))
    assert add(pts, R_est, t, R_gt, t) == pytest.approx(0.05 * np.sqrt(2))  # chord of 90 deg on r = 5 cm
    assert adds(pts, R_est, t, R_gt, t) == pytest.approx(0.0, abs=1e-9)
    assert add_s_or_add(pts, R_est, t, R_gt, t, symmetric=True) == pytest.approx(0.0, abs=1e-9)
    assert add_s_or_add(pts, R_est, t, R_gt, t, symmetric=False) == pytest.approx(0.05 * np.sqrt(2))


def test_symmetric_catalogue_object_sampled_points():
    catalog = load_catalog()
    bowl = catalog.resolve("024_bowl")  # symmetric, cylinder proxy about z
    assert catalog[bowl].symmetric
    pts = catalog.model_points(bowl, 2000)
    R_est, t = _rot_z(np.deg2rad(37.0)), np.array([0.0, 0.0, 1.0])
    e_add = add(pts, R_est, t, np.eye(3), t)
    e_adds = adds(pts, R_est, t, np.eye(3), t)
    assert e_add > 0.03
    assert e_adds < 0.005


def test_adds_handles_large_point_sets():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(50_000, 3)) * 0.05
    assert adds(pts, np.eye(3), np.zeros(3), np.eye(3), np.zeros(3)) == pytest.approx(0.0, abs=1e-12)


def test_vocap_evenly_spaced_errors():
    # mrec 0 .02 .04 .06 .08 .1, accuracies .25 .5 .75 1 and 1 at the right ends: .02 * 3.5 / .1
    assert vocap_auc([0.02, 0.04, 0.06, 0.08]) == pytest.approx(70.0)


def test_vocap_missed_instance_lowers_auc():
    # n = 5: accuracies .2 .4 .6 .8, last interval .8: .02 * 2.8 / .1
    assert vocap_auc([0.02, 0.04, 0.06, 0.08, np.inf]) == pytest.approx(56.0)
    assert vocap_auc([0.02, 0.04, 0.06, 0.08, np.inf]) < vocap_auc([0.02, 0.04, 0.06, 0.08])


def test_vocap_error_above_threshold_counts_in_n_only():
    # kept [0.05] with accuracy 1/2; both intervals (0, .05) and (.05, .1) take 1/2 (right-end rule)
    assert vocap_auc([0.05, 0.2]) == pytest.approx(50.0)
    assert vocap_auc([0.05, 0.2]) == pytest.approx(vocap_auc([0.05, np.inf]))


def test_vocap_ties_zero_errors_and_empty():
    # ties: intervals (0,.01) at 1/3, (.01,.02) at 2/3, (.02,.1) at 1 -> .01/3 + .01*2/3 + .08 = .09
    assert vocap_auc([0.02, 0.01, 0.02]) == pytest.approx(90.0)
    assert vocap_auc([0.0, 0.0]) == pytest.approx(100.0)
    assert vocap_auc([]) == 0.0
    assert vocap_auc([np.inf, np.inf]) == 0.0
    assert vocap_auc([0.1]) == pytest.approx(100.0)  # an error at the threshold is kept


def test_vocap_other_threshold_is_normalised():
    # 0.1d style threshold 0.01: .002 * .5 + .002 * 1 + .006 * 1 = .009 -> 90
    assert vocap_auc([0.002, 0.004], max_threshold=0.01) == pytest.approx(90.0)


def test_vocap_matches_posecnn_reference_on_random_vectors():
    rng = np.random.default_rng(3)
    for _ in range(20):
        errors = rng.uniform(0.0, 0.15, size=int(rng.integers(1, 40)))
        errors[rng.uniform(size=errors.size) < 0.2] = np.inf
        assert vocap_auc(errors) == pytest.approx(_vocap_reference(errors), abs=1e-9)
        assert 0.0 <= vocap_auc(errors) <= 100.0


def test_vocap_rejects_nan_and_bad_threshold():
    with pytest.raises(ValueError, match="NaN"):
        vocap_auc([0.01, np.nan])
    with pytest.raises(ValueError, match="max_threshold"):
        vocap_auc([0.01], max_threshold=0.0)


def test_accuracy_curve_counts_misses_as_failures():
    curve = accuracy_curve([0.01, 0.03, np.inf, 0.2], np.array([0.0, 0.01, 0.05, 0.1]))
    assert curve.tolist() == [0.0, 0.25, 0.5, 0.5]


def test_rotation_errors_and_spread():
    deg = np.radians
    R_gt = np.stack([np.eye(3), _rot_z(deg(30.0))])
    R = np.stack([_rot_z(deg(90.0)), _rot_z(deg(30.0)) @ np.diag([-1.0, -1.0, 1.0]) @ _rot_z(deg(10.0))])
    assert rotation_error_deg(R, R_gt) == pytest.approx([90.0, 170.0])
    # modulo a box's half turns: 90 deg about z stays 90; a half turn about z plus 10 deg is 10
    assert rotation_error_modulo_half_turns_deg(R, R_gt) == pytest.approx([90.0, 10.0])
    assert rotation_spread_deg(np.stack([_rot_z(deg(40.0))] * 3)) == pytest.approx(0.0, abs=1e-6)
    fan = np.stack([_rot_z(deg(a)) for a in (-30.0, -10.0, 10.0, 30.0)])  # mean 0: 30, 10, 10, 30 deg away
    assert rotation_spread_deg(fan) == pytest.approx(20.0)
    # the reference the reports quote: a uniformly random rotation's median error modulo half turns
    random = Rotation.random(20000, random_state=0).as_matrix()
    errors = rotation_error_modulo_half_turns_deg(random, np.broadcast_to(np.eye(3), random.shape))
    assert np.median(errors) == pytest.approx(79.0, abs=1.0)


def test_rotation_summary_counts_a_half_turn_right_only_where_the_full_error_is_the_modulo_one():
    deg = np.radians
    R_gt = np.stack([np.eye(3)] * 4)
    flip = np.diag([-1.0, -1.0, 1.0])
    R = np.stack([_rot_z(deg(10.0)), _rot_z(deg(40.0)), flip @ _rot_z(deg(20.0)), flip @ _rot_z(deg(50.0))])
    row = rotation_summary(rotation_error_deg(R, R_gt), rotation_error_modulo_half_turns_deg(R, R_gt))
    assert row["rotation_deg_modulo_half_turns"] == pytest.approx(30.0)  # median of 10, 40, 20, 50
    assert row["rotation_deg"] == pytest.approx(85.0)  # median of 10, 40, 160, 130
    assert row["rotation_under_30_deg"] == 0.5 and row["half_turn_right"] == 0.5
