"""Choose the detection score threshold of a checkpoint on its validation sequences (the ones
its `motpose train` run held out, read from the training config stored in the checkpoint), never
on the test split: the model runs once, then every candidate threshold is scored; prints and saves
the table and the threshold with the best ADD(-S) AUC. `--pose-source pnp` scores the poses from
PnP on the predicted keypoints instead of the pose head.

    .venv/bin/python tools/research/select_threshold.py runs/synpick_lite/best.pt --out results/threshold.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.eval.evaluator import evaluate_predictions
from motpose_core.eval.inference import run_model
from motpose_core.model.streaming import POSE_SOURCES, StreamingPredictor
from motpose_core.train.config import ConfigError, stored_train_config
from motpose_core.train.engine import split_sequences
from motpose_core.train.validation import pose_summary

CANDIDATES = (0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a checkpoint written by motpose train (best.pt, last.pt)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--pose-source", choices=POSE_SOURCES, default="regressed")
    args = parser.parse_args()
    model, _, extra = load_checkpoint(args.checkpoint)
    try:
        cfg = stored_train_config(args.checkpoint, extra)
        catalog = load_catalog(cfg.data.catalog, cfg.data.models_dir)
        _, val_seqs = split_sequences(cfg, catalog)
    except ConfigError as exc:
        parser.error(str(exc))
    predictor = StreamingPredictor(model, catalog, score_threshold=min(CANDIDATES),
                                   pose_source=args.pose_source)
    predictions = run_model(predictor, val_seqs, informed=False, progress=False)
    rows = []
    for threshold in CANDIDATES:
        result = evaluate_predictions(val_seqs, predictions, catalog, skip_first=predictor.window - 1,
                                      score_threshold=threshold)
        summary = pose_summary(result)
        row = {"threshold": threshold, "add_or_adds": summary["val_add_or_adds_auc"],
               "adds": summary["val_adds_auc"],
               "ce": summary["val_ce"], "fn": summary["val_fn"]}
        rows.append(row)
        print(f"threshold {threshold:.2f}: ADD(-S) {row['add_or_adds']:.2f}  ADD-S {row['adds']:.2f}  "
              f"CE {row['ce']:.3f}  FN {row['fn']:.3f}")
    best = max(rows, key=lambda r: r["add_or_adds"])
    print(f"best threshold on the validation sequences: {best['threshold']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"checkpoint": args.checkpoint, "pose_source": args.pose_source,
                                    "validation_sequences": [str(s.path) for s in val_seqs],
                                    "rows": rows, "best": best}, indent=2))


if __name__ == "__main__":
    main()
