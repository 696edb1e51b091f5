"""`motpose ablation`: evaluate a set of checkpoints on the same data, as the paper's Table VI.

`--checkpoint NAME=FILE` is repeated, e.g. "MOTPose=full.pt", "without temporal fusion=single.pt",
"without TEFM=no_tefm.pt", "without TOFM=no_tofm.pt", "T=4=t4.pt" (the name ends at the last '=').
Prints Table VI (mean AUC of ADD-S and ADD(-S)) and, for the same rows, Tables II-IV; saves one
JSON with every checkpoint's full result and one plot with every checkpoint's curves.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from motpose_core.catalog import load_catalog
from motpose_core.eval.command import (
    EvaluationError,
    add_common_arguments,
    curves_path,
    evaluate_checkpoint,
    load_sequences,
)
from motpose_core.eval.report import (
    format_ablation_table,
    format_coco_table,
    format_set_table,
    plot_accuracy_curves,
    write_json,
)


def parse_named_checkpoint(text: str) -> tuple[str, Path]:
    """'NAME=FILE' -> (NAME, FILE); the split is at the last '=' so names like 'T=4' work."""
    name, sep, file = text.rpartition("=")
    if not sep or not name.strip() or not file.strip():
        raise argparse.ArgumentTypeError(f"expected NAME=FILE, got {text!r}")
    return name.strip(), Path(file.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", action="append", required=True, type=parse_named_checkpoint,
                        metavar="NAME=FILE", help="a checkpoint and its row name; repeat for each row")
    add_common_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("ablation.json"), metavar="FILE.json",
                        help="result JSON; the curve plot goes beside it as FILE_curves.png")


def common_skip_first(paths: list[Path], requested: int | None) -> int:
    """Frames skipped for every checkpoint: --skip-first, else the largest T-1 (same frames for all)."""
    if requested is not None:
        return requested
    from motpose_core.checkpoint import read_checkpoint

    return max(read_checkpoint(p)[1].window - 1 for p in paths)


def format_ablation_report(results: dict[str, dict]) -> str:
    """Table VI, then the set and box tables with one row per checkpoint."""
    return "\n\n".join([
        format_ablation_table(results),
        format_set_table(results, "ce", "Table II: cardinality error [x10^-2]"),
        format_set_table(results, "fn", "Table III: false negatives [x10^-2]"),
        format_coco_table(results),
    ])


def run(args: argparse.Namespace) -> int:
    names = [name for name, _ in args.checkpoint]
    try:
        if len(set(names)) != len(names):
            raise EvaluationError(f"--checkpoint names must be unique, got {names}")
        for name, path in args.checkpoint:
            if not path.is_file():
                raise EvaluationError(f"{path}: checkpoint for {name!r} not found")
        catalog = load_catalog(args.objects, args.models)
        sequences = load_sequences(args.data, catalog)
        skip_first = common_skip_first([path for _, path in args.checkpoint], args.skip_first)
        results = {name: evaluate_checkpoint(path, sequences, catalog, args, skip_first=skip_first)
                   for name, path in args.checkpoint}
    except (ValueError, OSError) as exc:
        print(f"motpose ablation: error: {exc}", file=sys.stderr)
        return 2
    print(format_ablation_report(results))
    write_json(args.out, results)
    plot_accuracy_curves(results, curves_path(args.out))
    print(f"\nwrote {args.out} and {curves_path(args.out)}")
    return 0
