"""tools/research/oracle_poses.py: a results CSV with one part of each pose put right from the truth."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motpose_core.data.types import ObjectAnnotation
from motpose_core.eval.prediction import Prediction
from motpose_core.eval.rotation import rotation_error_deg
from motpose_core.geometry import HALF_TURNS

RESEARCH = Path(__file__).resolve().parents[1] / "tools" / "research"
SPEC = importlib.util.spec_from_file_location("oracle_poses", RESEARCH / "oracle_poses.py")
oracle_poses = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(oracle_poses)


def _truth(obj_id: int, R: np.ndarray, t: list[float]) -> ObjectAnnotation:
    return ObjectAnnotation(obj_id=obj_id, R=R, t=np.array(t), bbox_obj=np.zeros(4), bbox_visib=np.zeros(4),
                            visib_fract=1.0)


def test_each_variant_puts_its_part_right_from_the_nearest_true_object_of_the_class():
    R1, R2 = Rotation.from_euler("xyz", [[0.3, 0.1, -0.2], [1.0, -0.4, 0.6]]).as_matrix()
    truth = {(0, 1): [_truth(2, R1, [0.0, 0.0, 1.0]), _truth(2, R2, [0.3, 0.0, 1.0]),
                      _truth(5, R1, [0.0, 0.0, 0.8])]}
    off = Rotation.from_euler("z", 0.2).as_matrix()
    near_second = Prediction(2, 0.9, R2 @ HALF_TURNS[3] @ off, np.array([0.28, 0.01, 1.02]))
    stray = Prediction(7, 0.4, R1, np.array([0.1, 0.1, 1.0]))  # no true object of its class: as it is
    predictions = {(0, 1): [near_second, stray]}
    fixed = {name: oracle_poses.oracle(predictions, truth, fix)[(0, 1)]
             for name, fix in oracle_poses.VARIANTS.items()}
    assert np.array_equal(fixed["R_gt"][0].R, R2) and np.array_equal(fixed["R_gt"][0].t, near_second.t)
    assert np.array_equal(fixed["t_gt"][0].t, [0.3, 0.0, 1.0])
    assert np.array_equal(fixed["t_gt"][0].R, near_second.R)
    ray = fixed["depth_gt"][0].t  # the prediction's own ray, at the true depth
    assert ray[2] == pytest.approx(1.0) and ray[:2] == pytest.approx(near_second.t[:2] / 1.02)
    turned = fixed["half_turn"][0].R  # the half turn undone, the 0.2 rad about z left
    assert rotation_error_deg(turned[None], R2[None])[0] == pytest.approx(np.degrees(0.2))
    for name in oracle_poses.VARIANTS:
        assert fixed[name][1] is stray and fixed[name][0].score == 0.9
