"""BOP results CSV: read and write `scene_id,im_id,obj_id,score,R,t,time` as the BOP toolkit does.

R is 9 space-separated values (row-major), t 3 space-separated values in millimetres, time the
seconds spent on the image (-1 when unknown). Inside the project translations are metres.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from motpose_core.eval.prediction import Prediction
from motpose_core.geometry import is_rotation

HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
ROTATION_TOL = 1e-2  # written values may be rounded

FrameKey = tuple[int, int]  # (scene_id, im_id)


class ResultsCSVError(ValueError):
    """A results CSV is malformed; the message names the file and the line."""


def _floats(text: str, count: int, name: str, where: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError as exc:
        raise ResultsCSVError(f"{where}: column '{name}' is not numbers ({text!r})") from exc
    if values.size != count or not np.all(np.isfinite(values)):
        raise ResultsCSVError(f"{where}: column '{name}' needs {count} finite space-separated values, "
                              f"got {text!r}")
    return values


def _parse_row(row: list[str], where: str) -> tuple[FrameKey, Prediction]:
    if len(row) != len(HEADER):
        raise ResultsCSVError(f"{where}: expected {len(HEADER)} columns ({','.join(HEADER)}), got {len(row)}")
    try:
        scene_id, im_id, obj_id = int(row[0]), int(row[1]), int(row[2])
        score, time = float(row[3]), float(row[6])
    except ValueError as exc:
        raise ResultsCSVError(f"{where}: scene_id, im_id, obj_id must be integers and score, time numbers "
                              f"({exc})") from exc
    if not (np.isfinite(score) and np.isfinite(time)):
        raise ResultsCSVError(f"{where}: score and time must be finite")
    R = _floats(row[4], 9, "R", where).reshape(3, 3)
    if not is_rotation(R, ROTATION_TOL):
        raise ResultsCSVError(f"{where}: column 'R' is not a rotation matrix")
    t = _floats(row[5], 3, "t", where) / 1000.0
    return (scene_id, im_id), Prediction(obj_id, score, R, t, None, time)


def read_results_csv(path: str | Path) -> dict[FrameKey, list[Prediction]]:
    """Predictions per (scene_id, im_id); rows are validated, errors name the file and line."""
    path = Path(path)
    if not path.is_file():
        raise ResultsCSVError(f"{path}: results file not found")
    out: dict[FrameKey, list[Prediction]] = {}
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(h.strip() for h in header) != HEADER:
            raise ResultsCSVError(f"{path}:1: header must be '{','.join(HEADER)}', got {header!r}")
        for row in reader:
            if not row or all(not c.strip() for c in row):
                continue
            key, pred = _parse_row(row, f"{path}:{reader.line_num}")
            out.setdefault(key, []).append(pred)
    return out


def _join(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(values).ravel())


def write_results_csv(path: str | Path, predictions: Mapping[FrameKey, Iterable[Prediction]]) -> int:
    """Write predictions per (scene_id, im_id) in frame order; returns the number of rows."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = 0
    with path.open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(HEADER)
        for (scene_id, im_id), preds in sorted(predictions.items()):
            for p in preds:
                writer.writerow([int(scene_id), int(im_id), int(p.obj_id), repr(float(p.score)),
                                 _join(p.R), _join(np.asarray(p.t) * 1000.0), repr(float(p.time))])
                rows += 1
    return rows
