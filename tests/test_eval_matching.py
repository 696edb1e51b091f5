"""Matching predictions to ground truth, the visibility rule, skipping frames, informed detection and
the evaluator's result dict on small constructed sequences."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from motpose_core.catalog import load_catalog
from motpose_core.data.types import Frame, ObjectAnnotation, Sequence
from motpose_core.eval.evaluator import evaluate_predictions, frame_key
from motpose_core.eval.informed import filter_known, known_objects
from motpose_core.eval.matching import box_iou, greedy_match, match_frame
from motpose_core.eval.prediction import Prediction
from motpose_core.geometry import project_model

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
CATALOG = load_catalog()
BOX_ID, BOWL_ID = 2, 13  # cracker box (not symmetric), bowl (symmetric cylinder about z)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _annotation(obj_id: int, t, R=None, visib: float = 1.0) -> ObjectAnnotation:
    R = np.eye(3) if R is None else R
    t = np.asarray(t, dtype=np.float64)
    uv = project_model(CATALOG.model_points(obj_id, 1000), R, t, K)
    x0, y0 = uv.min(axis=0)
    x1, y1 = uv.max(axis=0)
    box = np.array([x0, y0, x1 - x0, y1 - y0])
    return ObjectAnnotation(obj_id, R, t, box, box.copy(), visib)


def _sequence(frames_objects: list[list[ObjectAnnotation]], split: str = "test_pick3", scene: int = 0):
    frames = [Frame(scene, i, Path(f"{i:06d}.jpg"), K, SIZE, objects=objs)
              for i, objs in enumerate(frames_objects)]
    return Sequence(Path(f"/data/{split}/{scene:06d}"), split, scene, frames)


def _box_of(ann: ObjectAnnotation) -> np.ndarray:
    x, y, w, h = ann.bbox_visib
    return np.array([x, y, x + w, y + h])


def _perfect(seq: Sequence, with_box: bool = True, score: float = 0.9) -> dict:
    return {frame_key(seq, f): [Prediction(o.obj_id, score, o.R.copy(), o.t.copy(),
                                           _box_of(o) if with_box else None) for o in f.objects]
            for f in seq.frames}


def _two_object_sequence(frames: int = 5) -> Sequence:
    return _sequence([[_annotation(BOX_ID, [-0.15, 0.0, 1.0]), _annotation(BOWL_ID, [0.15, 0.05, 1.0])]
                      for _ in range(frames)])


def test_box_iou_hand_values():
    iou = box_iou(np.array([[0, 0, 10, 10]]), np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]]))
    assert iou[0].tolist() == pytest.approx([1.0, 50 / 150, 0.0])


def test_duplicates_are_matched_by_box_overlap_in_score_order():
    gt_boxes = np.array([[0, 0, 10, 10], [100, 0, 110, 10]], dtype=float)
    pred_boxes = np.array([[101, 0, 111, 10], [1, 0, 11, 10], [99, 0, 109, 10]], dtype=float)
    assignment = greedy_match(np.array([5, 5, 5]), np.array([0.9, 0.8, 0.7]), pred_boxes, np.zeros((3, 3)),
                              np.array([5, 5]), gt_boxes, np.zeros((2, 3)))
    assert assignment.tolist() == [1, 0, -1]  # one prediction per GT at most: the third is left over


def test_higher_score_wins_and_class_must_agree():
    gt_boxes = np.array([[0, 0, 10, 10]], dtype=float)
    pred_boxes = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [0, 0, 10, 10]], dtype=float)
    assignment = greedy_match(np.array([3, 3, 4]), np.array([0.6, 0.95, 0.99]), pred_boxes, np.zeros((3, 3)),
                              np.array([3]), gt_boxes, np.zeros((1, 3)))
    assert assignment.tolist() == [-1, 0, -1]


def test_min_iou_requires_overlap():
    args = (np.array([1]), np.array([0.9]), np.array([[50, 50, 60, 60]], dtype=float), np.zeros((1, 3)),
            np.array([1]), np.array([[0, 0, 10, 10]], dtype=float), np.zeros((1, 3)))
    assert greedy_match(*args).tolist() == [-1]
    near = (args[0], args[1], np.array([[5, 5, 15, 15]], dtype=float), *args[3:])
    assert greedy_match(*near, min_iou=0.1).tolist() == [0]
    assert greedy_match(*near, min_iou=0.5).tolist() == [-1]


def test_low_visibility_ground_truth_is_ignored_with_its_prediction():
    boxes = np.array([[0, 0, 10, 10], [100, 0, 110, 10]], dtype=float)
    pred_boxes = np.array([[0, 0, 10, 10], [100, 0, 110, 10], [0, 0, 5, 5]])
    match = match_frame([1, 2, 7], [0.9, 0.9, 0.9], pred_boxes, np.zeros((3, 3)), [1, 2], boxes,
                        np.zeros((2, 3)), visib=[0.8, 0.1], min_visib=0.3)
    assert match.pairs == [(0, 0)]
    assert match.ignored_predictions == [1]
    assert match.false_positives == [2]
    assert match.missed_gt == []
    assert match.visible_gt == [0]


def test_low_scored_prediction_is_not_a_detection():
    match = match_frame([1], [0.2], np.array([[0, 0, 10, 10]]), np.zeros((1, 3)), [1],
                        np.array([[0, 0, 10, 10]]), np.zeros((1, 3)), visib=[1.0], score_threshold=0.5)
    assert match.pairs == [] and match.false_positives == [] and match.missed_gt == [0]


def test_perfect_predictions_score_full_marks():
    seq = _two_object_sequence()
    result = evaluate_predictions([seq], _perfect(seq), CATALOG, skip_first=0)
    rows = {r["obj_id"]: r for r in result["pose"]["per_object"]}
    assert set(rows) == {BOX_ID, BOWL_ID}
    assert rows[BOWL_ID]["symmetric"] and not rows[BOX_ID]["symmetric"]
    for row in rows.values():
        assert row["instances"] == 5 and row["detected"] == 5
        for key in ("adds", "add_or_adds", "adds_01d", "add_or_adds_01d"):
            assert row[key] == pytest.approx(100.0)
    assert result["pose"]["mean"]["add_or_adds"] == pytest.approx(100.0)
    assert result["cardinality"]["test_pick3"]["ce"] == 0.0
    assert result["cardinality"]["all"]["fn"] == 0.0
    assert result["coco"]["AP"] == pytest.approx(1.0)
    assert result["frames"] == {"sequences": 1, "total": 5, "evaluated": 5, "prediction_frames_unused": 0}


def test_skip_first_frames_of_each_sequence():
    seq = _two_object_sequence(frames=6)
    preds = _perfect(seq)
    for f in seq.frames[:2]:
        preds[frame_key(seq, f)] = []  # the model gives nothing before its window is full
    skipped = evaluate_predictions([seq], preds, CATALOG, skip_first=2)
    assert skipped["frames"]["evaluated"] == 4
    assert skipped["pose"]["mean"]["adds"] == pytest.approx(100.0)
    assert skipped["cardinality"]["all"]["fn"] == 0.0
    full = evaluate_predictions([seq], preds, CATALOG, skip_first=0)
    assert full["pose"]["mean"]["adds"] < 100.0
    assert full["cardinality"]["all"]["fn"] == pytest.approx(4 / 12)
    assert full["cardinality"]["all"]["ce"] == pytest.approx(2 / 6)  # two frames with CE 1, four with 0


def test_missed_instance_lowers_auc():
    seq = _two_object_sequence(frames=4)
    preds = _perfect(seq)
    key = frame_key(seq, seq.frames[3])
    preds[key] = [p for p in preds[key] if p.obj_id != BOX_ID]
    result = evaluate_predictions([seq], preds, CATALOG, skip_first=0)
    rows = {r["obj_id"]: r for r in result["pose"]["per_object"]}
    assert rows[BOX_ID]["detected"] == 3
    assert rows[BOX_ID]["adds"] == pytest.approx(75.0)  # errors 0, 0, 0, inf -> accuracy 3/4 everywhere
    assert rows[BOWL_ID]["adds"] == pytest.approx(100.0)
    assert result["pose"]["mean"]["adds"] == pytest.approx(87.5)


def test_symmetric_object_rotated_about_its_axis_in_the_evaluator():
    seq = _two_object_sequence(frames=2)
    preds = _perfect(seq)
    for plist in preds.values():
        for p in plist:
            p.R = p.R @ _rot_z(np.deg2rad(60.0))  # about the model's z axis
    result = evaluate_predictions([seq], preds, CATALOG, skip_first=0)
    rows = {r["obj_id"]: r for r in result["pose"]["per_object"]}
    assert rows[BOWL_ID]["add_or_adds"] == rows[BOWL_ID]["adds"] > 95.0  # ADD(-S) = ADD-S for the bowl
    assert rows[BOX_ID]["add_or_adds"] < rows[BOX_ID]["adds"] - 20.0  # the box is not symmetric: ADD counts
    assert rows[BOWL_ID]["add_or_adds_01d"] > rows[BOX_ID]["add_or_adds_01d"]


def test_low_visibility_objects_are_neither_rewarded_nor_punished():
    hidden = _annotation(BOWL_ID, [0.15, 0.05, 1.0], visib=0.1)
    seq = _sequence([[_annotation(BOX_ID, [-0.15, 0.0, 1.0]), hidden]] * 3)
    with_hidden = evaluate_predictions([seq], _perfect(seq), CATALOG, skip_first=0)
    preds = {k: [p for p in v if p.obj_id == BOX_ID] for k, v in _perfect(seq).items()}
    without_hidden = evaluate_predictions([seq], preds, CATALOG, skip_first=0)
    for result in (with_hidden, without_hidden):
        assert [r["obj_id"] for r in result["pose"]["per_object"]] == [BOX_ID]
        assert result["cardinality"]["all"]["ce"] == 0.0
        assert result["coco"]["AP"] == pytest.approx(1.0)


def test_predictions_without_boxes_use_projected_model_boxes():
    seq = _two_object_sequence(frames=3)
    result = evaluate_predictions([seq], _perfect(seq, with_box=False), CATALOG, skip_first=0, gt_box="obj")
    assert result["pose"]["mean"]["adds"] == pytest.approx(100.0)
    assert result["coco"]["AP"] == pytest.approx(1.0)


def test_cardinality_per_split_and_pooled():
    a = _two_object_sequence(frames=2)
    b = _sequence([[_annotation(BOX_ID, [0.0, 0.0, 1.0])]] * 2, split="test_move3", scene=1)
    preds = {**_perfect(a), **_perfect(b)}
    extra = Prediction(5, 0.9, np.eye(3), np.array([0.0, 0.2, 1.0]), np.array([300.0, 400.0, 340.0, 440.0]))
    preds[frame_key(b, b.frames[1])] = [*preds[frame_key(b, b.frames[1])], extra]
    result = evaluate_predictions([a, b], preds, CATALOG, skip_first=0)
    card = result["cardinality"]
    assert card["test_move3"]["ce"] == pytest.approx(0.5)  # frames: 0 and 1/1
    assert card["test_pick3"]["ce"] == 0.0
    assert card["all"]["ce"] == pytest.approx(0.25)
    assert card["all"]["fn"] == 0.0
    assert card["all"]["gt_instances"] == 6


def test_inputs_are_validated():
    seq = _two_object_sequence(frames=1)
    with pytest.raises(ValueError, match="scene 0"):
        evaluate_predictions([seq, seq], {}, CATALOG)
    bad = {frame_key(seq, seq.frames[0]): [Prediction(99, 0.9, np.eye(3), np.ones(3))]}
    with pytest.raises(ValueError, match="object id 99"):
        evaluate_predictions([seq], bad, CATALOG)
    with pytest.raises(ValueError, match="gt_box"):
        evaluate_predictions([seq], {}, CATALOG, gt_box="mask")


def test_known_objects_and_filter():
    seq = _sequence([[_annotation(1, [0, 0, 1]), _annotation(1, [0.1, 0, 1])], [_annotation(4, [0, 0, 1])]])
    assert known_objects(seq) == Counter({1: 2, 4: 1})
    scored = [(1, 0.5), (1, 0.9), (1, 0.7), (4, 0.6), (8, 0.99)]
    preds = [Prediction(i, s, np.eye(3), np.ones(3)) for i, s in scored]
    kept = filter_known(preds, known_objects(seq))
    assert [(p.obj_id, p.score) for p in kept] == [(1, 0.9), (1, 0.7), (4, 0.6)]
