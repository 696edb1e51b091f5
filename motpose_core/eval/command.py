"""`motpose evaluate`: score a checkpoint (run streaming, as deployed) or a BOP results CSV.

Prints the paper's Tables I-IV (per-object AUC of ADD-S / ADD(-S), cardinality error, false
negatives, box AP / AR) and saves the result dict as JSON with an accuracy-threshold plot beside it.
`--informed` adds the informed-detection scenario: each sequence's true object list is given to the
model's known-object filter (or applied to the CSV's detections) and CE / FN are reported again.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import Any

from motpose_core.catalog import ObjectCatalog, load_catalog
from motpose_core.checkpoint import SHIPPED_CHECKPOINT
from motpose_core.data.reader import find_sequences, read_sequence
from motpose_core.data.types import Sequence
from motpose_core.eval.evaluator import FrameKey, evaluate_predictions, frame_key
from motpose_core.eval.inference import run_model
from motpose_core.eval.informed import filter_known, known_objects
from motpose_core.eval.prediction import Prediction
from motpose_core.eval.report import format_report, plot_accuracy_curves, write_json
from motpose_core.eval.results_csv import read_results_csv, write_results_csv
from motpose_core.precision import PRECISIONS

PAPER_SKIP_FIRST = 7  # T - 1 with the paper's T = 8, used when no checkpoint tells T


class EvaluationError(ValueError):
    """A problem with the command's inputs, reported without a traceback."""


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by `evaluate` and `ablation`."""
    parser.add_argument("--data", nargs="+", required=True, type=Path, metavar="DIR",
                        help="split, dataset or sequence directories (BOP / SynPick layout)")
    parser.add_argument("--objects", type=Path, default=None, metavar="FILE",
                        help="object catalogue YAML (default: YCB-V)")
    parser.add_argument("--models", type=Path, default=None, metavar="DIR",
                        help="BOP models/ folder (models_info.json, obj_*.ply) for sizes and meshes")
    parser.add_argument("--skip-first", type=int, default=None, metavar="N",
                        help="frames skipped at the start of each sequence (default: T-1 of the checkpoint, "
                             f"{PAPER_SKIP_FIRST} for a CSV)")
    parser.add_argument("--min-visib", type=float, default=0.3, help="visibility below which GT is ignored")
    parser.add_argument("--score-threshold", type=float, default=0.5,
                        help="score a detection needs for the pose and set metrics (COCO uses all)")
    parser.add_argument("--detect-threshold", type=float, default=0.05,
                        help="score threshold of the predictor when running a checkpoint")
    parser.add_argument("--duplicate-iou", type=float, default=None,
                        help="same-class detections whose boxes overlap more are one, the best kept (the "
                             "predictor's suppression; default: the node's, DUPLICATE_IOU in "
                             "motpose_core/model/postprocess.py; 1 keeps all)")
    parser.add_argument("--min-iou", type=float, default=0.0,
                        help="box IoU a prediction needs over its ground truth to be matched")
    parser.add_argument("--num-points", type=int, default=1000, help="model points for ADD / ADD-S")
    parser.add_argument("--pose-source", default="regressed", choices=("regressed", "pnp"),
                        help="pose of the model's detections: regressed, or PnP on its keypoints")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS,
                        help="compute precision (auto: bf16 where the CPU / GPU has bf16 units, else fp32)")
    parser.add_argument("--informed", action="store_true",
                        help="also evaluate informed detection (known objects per sequence)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--checkpoint", type=Path, default=None, metavar="FILE",
                        help=f"model checkpoint (default: the shipped {SHIPPED_CHECKPOINT.name})")
    source.add_argument("--results", type=Path, default=None, metavar="FILE.csv",
                        help="BOP results CSV (scene_id,im_id,obj_id,score,R,t,time) instead of a model")
    add_common_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("evaluation.json"), metavar="FILE.json",
                        help="result JSON; the curve plot goes beside it as FILE_curves.png")
    parser.add_argument("--write-csv", type=Path, default=None, metavar="FILE.csv",
                        help="write the model's predictions as a BOP results CSV")


def load_sequences(paths: Seq[Path], catalog: ObjectCatalog) -> list[Sequence]:
    """All sequences under the given directories, ground truth at every visibility."""
    return [read_sequence(p, min_visib=0.0, catalog=catalog) for root in paths for p in find_sequences(root)]


def resolve_checkpoint(path: Path | None) -> Path:
    """The given checkpoint, or the shipped one; a clear error when it does not exist."""
    if path is None:
        if not SHIPPED_CHECKPOINT.is_file():
            raise EvaluationError(f"no --checkpoint given and the shipped checkpoint {SHIPPED_CHECKPOINT} "
                                  "does not exist; pass --checkpoint FILE or --results FILE.csv")
        return SHIPPED_CHECKPOINT
    if not path.is_file():
        raise EvaluationError(f"{path}: checkpoint not found")
    return path


def _unique_scene_ids(sequences: Seq[Sequence], why: str) -> dict[int, Sequence]:
    by_scene: dict[int, Sequence] = {}
    for seq in sequences:
        other = by_scene.get(int(seq.scene_id))
        if other is not None:
            raise EvaluationError(f"{why}: scene id {seq.scene_id} occurs in {other.path} and {seq.path}; "
                                  "a BOP CSV holds one split, evaluate one split at a time")
        by_scene[int(seq.scene_id)] = seq
    return by_scene


def csv_predictions(path: Path, sequences: Seq[Sequence]) -> dict[FrameKey, list[Prediction]]:
    """A results CSV keyed by (split, scene_id, im_id) of the given sequences."""
    by_scene = _unique_scene_ids(sequences, str(path))
    rows = read_results_csv(path)
    out = {}
    for (scene_id, im_id), preds in rows.items():
        seq = by_scene.get(scene_id)
        out[(str(seq.split) if seq else "?", scene_id, im_id)] = preds
    if rows and not any(k[0] != "?" for k in out):
        raise EvaluationError(f"{path}: no scene id of the results is among the data's scenes "
                              f"{sorted(by_scene)}")
    return out


def informed_predictions(sequences: Seq[Sequence], predictions: dict[FrameKey, list[Any]]) -> dict:
    """Detections limited to each sequence's true object list (for results without class scores)."""
    out = {}
    for seq in sequences:
        known = known_objects(seq)
        for frame in seq.frames:
            key = frame_key(seq, frame)
            out[key] = filter_known(predictions.get(key, []), known)
    return out


def _evaluate(sequences: Seq[Sequence], predictions: dict, catalog: ObjectCatalog, args: argparse.Namespace,
              skip_first: int, gt_box: str) -> dict:
    return evaluate_predictions(sequences, predictions, catalog, skip_first=skip_first,
                                min_visib=args.min_visib, score_threshold=args.score_threshold,
                                min_iou=args.min_iou, num_points=args.num_points, gt_box=gt_box,
                                progress=not args.no_progress)


def evaluate_checkpoint(path: Path, sequences: Seq[Sequence], catalog: ObjectCatalog,
                        args: argparse.Namespace, write_csv: Path | None = None,
                        skip_first: int | None = None) -> dict:
    """Run one checkpoint over the sequences and evaluate it (and its informed run with --informed).

    Frames skipped per sequence: `skip_first`, else --skip-first, else the checkpoint's T-1.
    """
    from motpose_core.checkpoint import load_checkpoint
    from motpose_core.device import resolve_device
    from motpose_core.model.postprocess import DUPLICATE_IOU
    from motpose_core.model.streaming import StreamingPredictor
    from motpose_core.precision import checkpoint_precision

    if write_csv is not None:
        _unique_scene_ids(sequences, str(write_csv))
    device = resolve_device(args.device)
    model, cfg, extra = load_checkpoint(path, device)
    precision = checkpoint_precision(args.precision, extra.get("precision"), device)
    duplicate_iou = DUPLICATE_IOU if args.duplicate_iou is None else args.duplicate_iou
    predictor = StreamingPredictor(model, catalog, device=device, score_threshold=args.detect_threshold,
                                   pose_source=args.pose_source, precision=precision,
                                   duplicate_iou=duplicate_iou)
    if skip_first is None:
        skip_first = args.skip_first if args.skip_first is not None else cfg.window - 1
    progress = not args.no_progress
    predictions = run_model(predictor, sequences, False, progress)
    if write_csv is not None:
        rows = write_results_csv(write_csv, {(k[1], k[2]): v for k, v in predictions.items()})
        print(f"wrote {rows} result rows to {write_csv}")
    result = _evaluate(sequences, predictions, catalog, args, skip_first, "visib")
    if args.informed:
        informed = run_model(predictor, sequences, True, progress)
        result["informed"] = _evaluate(sequences, informed, catalog, args, skip_first, "visib")
    result["source"] = {"checkpoint": str(path), "window": cfg.window, "duplicate_iou": duplicate_iou,
                        "model": cfg.to_dict()}
    return result


def evaluate_csv(path: Path, sequences: Seq[Sequence], catalog: ObjectCatalog,
                 args: argparse.Namespace) -> dict:
    """Evaluate a BOP results CSV; its boxes are the projected model points (compared with bbox_obj)."""
    predictions = csv_predictions(path, sequences)
    skip_first = args.skip_first if args.skip_first is not None else PAPER_SKIP_FIRST
    result = _evaluate(sequences, predictions, catalog, args, skip_first, "obj")
    if args.informed:
        result["informed"] = _evaluate(sequences, informed_predictions(sequences, predictions), catalog, args,
                                       skip_first, "obj")
    result["source"] = {"results_csv": str(path)}
    return result


def _check_args(args: argparse.Namespace) -> None:
    if args.skip_first is not None and args.skip_first < 0:
        raise EvaluationError(f"--skip-first must be >= 0, got {args.skip_first}")
    if not 0.0 <= args.min_visib <= 1.0:
        raise EvaluationError(f"--min-visib must be in [0, 1], got {args.min_visib}")
    if args.duplicate_iou is not None and not 0.0 < args.duplicate_iou <= 1.0:
        raise EvaluationError(f"--duplicate-iou must be in (0, 1], got {args.duplicate_iou}")
    if args.num_points < 1:
        raise EvaluationError(f"--num-points must be positive, got {args.num_points}")
    if args.detect_threshold > args.score_threshold:
        raise EvaluationError(f"--detect-threshold {args.detect_threshold} must not exceed "
                              f"--score-threshold {args.score_threshold}")


def curves_path(out: Path) -> Path:
    """The plot written beside a result JSON."""
    return out.with_name(out.stem + "_curves.png")


def run(args: argparse.Namespace) -> int:
    try:
        _check_args(args)
        catalog = load_catalog(args.objects, args.models)
        if args.results is not None:
            if args.write_csv is not None:
                raise EvaluationError("--write-csv writes a model's predictions; it cannot go with --results")
            sequences = load_sequences(args.data, catalog)
            result = evaluate_csv(args.results, sequences, catalog, args)
        else:
            checkpoint = resolve_checkpoint(args.checkpoint)
            sequences = load_sequences(args.data, catalog)
            result = evaluate_checkpoint(checkpoint, sequences, catalog, args, args.write_csv)
    except (ValueError, OSError) as exc:
        print(f"motpose evaluate: error: {exc}", file=sys.stderr)
        return 2
    print(format_report(result))
    write_json(args.out, result)
    plot_accuracy_curves({"MOTPose": result}, curves_path(args.out))
    print(f"\nwrote {args.out} and {curves_path(args.out)}")
    return 0
