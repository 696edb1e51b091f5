"""BOP results CSV: round trip, units and errors that name the file and line."""

from __future__ import annotations

import numpy as np
import pytest

from motpose_core.eval.prediction import Prediction
from motpose_core.eval.results_csv import HEADER, ResultsCSVError, read_results_csv, write_results_csv


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def test_round_trip(tmp_path):
    preds = {
        (48, 1): [Prediction(1, 0.9, _rot_x(0.3), np.array([0.1, -0.05, 0.8]), time=0.031),
                  Prediction(13, 0.55, np.eye(3), np.array([0.0, 0.0, 1.2]), time=0.031)],
        (49, 7): [Prediction(21, 0.7, _rot_x(-1.0), np.array([-0.2, 0.1, 0.9]))],
    }
    path = tmp_path / "motpose_ycbv-test.csv"
    assert write_results_csv(path, preds) == 3
    back = read_results_csv(path)
    assert sorted(back) == [(48, 1), (49, 7)]
    for key, plist in preds.items():
        for a, b in zip(plist, back[key], strict=True):
            assert (a.obj_id, a.score, a.time) == (b.obj_id, b.score, b.time)
            np.testing.assert_array_equal(a.R, b.R)
            np.testing.assert_allclose(a.t, b.t, rtol=0, atol=1e-15)
            assert b.box_xyxy is None


def test_file_layout_is_bop(tmp_path):
    path = tmp_path / "r.csv"
    write_results_csv(path, {(2, 5): [Prediction(3, 0.5, np.eye(3), np.array([0.001, 0.002, 0.5]))]})
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(HEADER)
    scene, im, obj, score, R, t, time = lines[1].split(",")
    assert (scene, im, obj, float(score), float(time)) == ("2", "5", "3", 0.5, -1.0)
    assert [float(v) for v in R.split()] == [1, 0, 0, 0, 1, 0, 0, 0, 1]
    assert [float(v) for v in t.split()] == pytest.approx([1.0, 2.0, 500.0])  # millimetres


def test_reads_bop_toolkit_style_file(tmp_path):
    path = tmp_path / "bop.csv"
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n"
                    "48,1,1,0.95,1 0 0 0 1 0 0 0 1,10.5 -20 800,0.12\n\n"
                    "48,1,5,0.5,0 -1 0 1 0 0 0 0 1,0 0 1000,0.12\n")
    rows = read_results_csv(path)
    assert [p.obj_id for p in rows[(48, 1)]] == [1, 5]
    np.testing.assert_allclose(rows[(48, 1)][0].t, [0.0105, -0.02, 0.8])


@pytest.mark.parametrize(("line", "message"), [
    ("48,1,1,0.9,1 0 0 0 1 0 0 0 1,0 0 800", "expected 7 columns"),
    ("48,x,1,0.9,1 0 0 0 1 0 0 0 1,0 0 800,1", "must be integers"),
    ("48,1,1,0.9,1 0 0 0 1 0 0 0,0 0 800,1", "'R' needs 9"),
    ("48,1,1,0.9,1 0 0 0 1 0 0 0 a,0 0 800,1", "'R' is not numbers"),
    ("48,1,1,0.9,2 0 0 0 1 0 0 0 1,0 0 800,1", "not a rotation"),
    ("48,1,1,0.9,1 0 0 0 1 0 0 0 1,0 800,1", "'t' needs 3"),
    ("48,1,1,nan,1 0 0 0 1 0 0 0 1,0 0 800,1", "finite"),
])
def test_bad_rows_name_file_and_line(tmp_path, line, message):
    path = tmp_path / "bad.csv"
    path.write_text(",".join(HEADER) + "\n48,1,2,0.5,1 0 0 0 1 0 0 0 1,0 0 700,1\n" + line + "\n")
    with pytest.raises(ResultsCSVError, match=message) as info:
        read_results_csv(path)
    assert f"{path}:3:" in str(info.value)


def test_bad_header_and_missing_file(tmp_path):
    path = tmp_path / "h.csv"
    path.write_text("scene,im,obj\n")
    with pytest.raises(ResultsCSVError, match=r"h\.csv:1: header"):
        read_results_csv(path)
    with pytest.raises(ResultsCSVError, match="not found"):
        read_results_csv(tmp_path / "missing.csv")
