"""Which part of the pose holds ADD(-S) back: a BOP results CSV with one part of each prediction put
right from the ground truth, to evaluate beside the CSV as it is.

Each prediction of a frame is paired with the true object of its class in that frame whose
translation is nearest its own (none: it is left as it is, a false positive stays one). One variant
per part, each written as `<out>_<variant>.csv`:
- `R_gt`: the true rotation (what the translation, the detections and their classes allow);
- `t_gt`: the true translation (what the rotation allows);
- `depth_gt`: the translation moved along its own ray to the true depth (what the depth costs);
- `half_turn`: the predicted rotation turned by the half turn about a model axis (`HALF_TURNS`) that
  takes it nearest the truth (what a right half turn would give).
`motpose evaluate --results <out>_<variant>.csv --data SPLIT --skip-first T-1` scores each; the
CSV itself comes from `motpose evaluate --checkpoint ... --write-csv` (one split per CSV).

    motpose evaluate --checkpoint runs/x/best.pt --data data/test/test_pick3 --write-csv runs/x/pick3.csv
    .venv/bin/python tools/research/oracle_poses.py runs/x/pick3.csv --data data/test/test_pick3 \\
        --out runs/x/pick3
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from motpose_core.catalog import load_catalog
from motpose_core.data.reader import find_sequences, read_sequence
from motpose_core.data.types import ObjectAnnotation
from motpose_core.eval.results_csv import Prediction, read_results_csv, write_results_csv
from motpose_core.eval.rotation import rotation_error_deg
from motpose_core.geometry import HALF_TURNS

Fix = Callable[[Prediction, ObjectAnnotation], tuple[np.ndarray, np.ndarray]]


def nearest_turn(R: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """R (3, 3) turned by the half turn of `HALF_TURNS` that takes it nearest R_gt."""
    turned = R[None] @ HALF_TURNS  # (4, 3, 3)
    return turned[int(np.argmin(rotation_error_deg(turned, np.broadcast_to(R_gt, turned.shape))))]


VARIANTS: dict[str, Fix] = {
    "R_gt": lambda p, o: (o.R, p.t),
    "t_gt": lambda p, o: (p.R, o.t),
    "depth_gt": lambda p, o: (p.R, p.t * (o.t[2] / p.t[2])),
    "half_turn": lambda p, o: (nearest_turn(p.R, o.R), p.t),
}


def truth_by_frame(folders: list[str]) -> dict[tuple[int, int], list[ObjectAnnotation]]:
    """(scene_id, im_id) -> the frame's true objects, over the sequences of the folders."""
    catalog = load_catalog()
    frames = {}
    for folder in folders:
        for path in find_sequences(folder):
            for frame in read_sequence(path, catalog=catalog).frames:
                frames[(frame.scene_id, frame.im_id)] = frame.objects
    return frames


def oracle(predictions: dict, truth: dict, fix: Fix) -> dict:
    """The predictions per (scene_id, im_id) with `fix` applied to each one that has a true object of
    its class in its frame (the one nearest its translation)."""
    out = {}
    for key, preds in predictions.items():
        fixed = []
        for p in preds:
            same = [o for o in truth.get(key, []) if o.obj_id == p.obj_id]
            if same:
                obj = min(same, key=lambda o: float(np.linalg.norm(o.t - p.t)))
                R, t = fix(p, obj)
                p = dataclasses.replace(p, R=np.asarray(R, dtype=np.float64),
                                        t=np.asarray(t, dtype=np.float64))
            fixed.append(p)
        out[key] = fixed
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, help="a BOP results CSV (motpose evaluate --write-csv)")
    parser.add_argument("--data", nargs="+", required=True, help="the split folder(s) it was made on")
    parser.add_argument("--out", required=True, help="prefix of the variants' CSVs")
    args = parser.parse_args(argv)
    predictions = read_results_csv(args.results)
    truth = truth_by_frame(args.data)
    for name, fix in VARIANTS.items():
        path = Path(f"{args.out}_{name}.csv")
        rows = write_results_csv(path, oracle(predictions, truth, fix))
        print(f"wrote {path} ({rows} rows)")


if __name__ == "__main__":
    main()
