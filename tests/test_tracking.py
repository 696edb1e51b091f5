"""The tracker: stable ids across frames, class-aware gated Hungarian matching, retirement, reset."""

from __future__ import annotations

import numpy as np
import pytest

from motpose_core.tracking import Tracker, box_iou


def _frame(objs):
    """objs: list of (obj_id, (x, y, z), (x1, y1, x2, y2))."""
    ids = [o[0] for o in objs]
    centers = np.array([o[1] for o in objs], dtype=float).reshape(-1, 3)
    boxes = np.array([o[2] for o in objs], dtype=float).reshape(-1, 4)
    return ids, centers, boxes


def test_box_iou():
    a = np.array([[0, 0, 10, 10], [0, 0, 0, 0]])
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]])
    iou = box_iou(a, b)
    np.testing.assert_allclose(iou[0], [1.0, 50 / 150, 0.0])
    np.testing.assert_allclose(iou[1], [0.0, 0.0, 0.0])


def test_ids_stable_while_objects_move_and_order_changes():
    tr = Tracker()
    a0 = (2, (0.0, 0.0, 1.0), (100, 100, 150, 160))
    b0 = (2, (0.2, 0.0, 1.0), (300, 100, 350, 160))
    c0 = (5, (0.0, 0.2, 1.0), (100, 300, 150, 360))
    first = tr.update(*_frame([a0, b0, c0]))
    assert len(set(first)) == 3
    ids = dict(zip("abc", first, strict=True))
    for k in range(1, 6):  # each moves 1 cm per frame, input order shuffled
        d = 0.01 * k
        a = (2, (d, 0.0, 1.0), (100 + 5 * k, 100, 150 + 5 * k, 160))
        b = (2, (0.2 + d, 0.0, 1.0), (300 + 5 * k, 100, 350 + 5 * k, 160))
        c = (5, (0.0, 0.2 + d, 1.0), (100, 300 + 5 * k, 150, 360 + 5 * k))
        got = tr.update(*_frame([c, a, b]))
        assert got == [ids["c"], ids["a"], ids["b"]]


def test_different_class_never_matches():
    tr = Tracker()
    [first] = tr.update(*_frame([(1, (0, 0, 1), (0, 0, 10, 10))]))
    [second] = tr.update(*_frame([(3, (0, 0, 1), (0, 0, 10, 10))]))
    assert second != first


def test_gate_rejects_far_jumps_without_overlap():
    tr = Tracker(gate_m=0.05, min_iou=0.1)
    [first] = tr.update(*_frame([(1, (0, 0, 1), (0, 0, 10, 10))]))
    [far] = tr.update(*_frame([(1, (0.5, 0, 1), (200, 200, 210, 210))]))
    assert far != first
    # overlap in the image alone is enough (e.g. a depth error along the viewing ray)
    [near_2d] = tr.update(*_frame([(1, (0.5, 0, 1.6), (201, 200, 211, 210))]))
    assert near_2d == far


def test_missed_frames_then_retired():
    tr = Tracker(max_missed=2)
    obj = (4, (0, 0, 1), (0, 0, 10, 10))
    [tid] = tr.update(*_frame([obj]))
    assert tr.update(*_frame([])) == []
    assert tr.update(*_frame([])) == []
    assert tr.live_ids == [tid]  # missed twice: still alive
    assert tr.update(*_frame([obj])) == [tid]  # comes back with the same id
    for _ in range(3):
        tr.update(*_frame([]))
    assert tr.live_ids == []  # missed three times: retired
    [new] = tr.update(*_frame([obj]))
    assert new != tid


def test_two_instances_of_one_class_are_kept_apart():
    tr = Tracker()
    left = (7, (-0.1, 0, 1), (0, 0, 40, 40))
    right = (7, (0.1, 0, 1), (100, 0, 140, 40))
    ids = tr.update(*_frame([left, right]))
    assert tr.update(*_frame([right, left])) == ids[::-1]
    # one instance leaves: the remaining keeps its id
    assert tr.update(*_frame([right])) == [ids[1]]


def test_reset_forgets_tracks_and_does_not_reuse_ids():
    tr = Tracker()
    obj = (1, (0, 0, 1), (0, 0, 10, 10))
    [a] = tr.update(*_frame([obj]))
    tr.reset()
    assert tr.live_ids == []
    [b] = tr.update(*_frame([obj]))
    assert b != a


def test_invalid_settings():
    with pytest.raises(ValueError, match="gate_m"):
        Tracker(gate_m=0)
    with pytest.raises(ValueError, match="max_missed"):
        Tracker(max_missed=-1)
