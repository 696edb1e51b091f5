"""Training curves: the loss (and validation metrics, when logged) of one or more runs from their
`metrics.jsonl`, drawn into one PNG; `motpose plot-training NAME=metrics.jsonl ... --out FILE.png`.
A run trained in stages (a second schedule started with `motpose train --init-from`) is drawn as one
curve from its logs in order, `NAME=first.jsonl,second.jsonl`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

VAL_METRICS = {"val_add_or_adds_auc": "ADD(-S) AUC", "val_adds_auc": "ADD-S AUC"}  # logged key: plot label


def read_metrics(path: str | Path) -> list[dict]:
    """The records of a metrics.jsonl; a bad line is an error naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: metrics log not found")
    records = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{number}: not a JSON record ({exc})") from exc
        if not isinstance(record, dict) or "type" not in record:
            raise ValueError(f"{path}:{number}: a record needs a 'type' (step or epoch)")
        records.append(record)
    return records


def chain_metrics(stages: list[list[dict]]) -> list[dict]:
    """The records of consecutive training stages as one run: each stage's steps and epochs continue
    after the last step and epoch of the stages before it."""
    chained: list[dict] = []
    step_offset, epoch_offset = 0, 0
    for records in stages:
        moved = [_shifted(r, step_offset, epoch_offset) for r in records]
        chained += moved
        step_offset = max((r["step"] for r in moved if "step" in r), default=step_offset)
        epoch_offset = max((r["epoch"] + 1 for r in moved if "epoch" in r), default=epoch_offset)
    return chained


def _shifted(record: dict, steps: int, epochs: int) -> dict:
    """A copy of a metrics record with `steps` and `epochs` added to its step and epoch."""
    moved = dict(record)
    if "step" in moved:
        moved["step"] += steps
    if "epoch" in moved:
        moved["epoch"] += epochs
    return moved


def plot_training_curves(runs: dict[str, list[dict]], out: str | Path) -> Path:
    """Loss per logged step and validation loss per epoch (left), validation AUCs per epoch (right)."""
    out = Path(out)
    with_metrics = any(VAL_METRICS.keys() & r.get("val", {}).keys() for recs in runs.values() for r in recs)
    columns = 2 if with_metrics else 1
    fig, axes = plt.subplots(1, columns, figsize=(5.5 * columns, 4), squeeze=False)
    loss_ax = axes[0, 0]
    for name, records in runs.items():
        steps = [r for r in records if r["type"] == "step"]
        epochs = [r for r in records if r["type"] == "epoch"]
        line = loss_ax.plot([r["step"] for r in steps], [r["loss"] for r in steps], label=f"{name} train")[0]
        val = [(r["step"], r["val"]["loss"]) for r in epochs if "loss" in r.get("val", {})]
        if val:
            loss_ax.plot(*zip(*val, strict=True), "o--", color=line.get_color(), label=f"{name} val")
        if with_metrics:
            for key, style in zip(VAL_METRICS, ("o-", "s:"), strict=True):
                points = [(r["epoch"], r["val"][key]) for r in epochs if key in r.get("val", {})]
                if points:
                    axes[0, 1].plot(*zip(*points, strict=True), style, color=line.get_color(),
                                    label=f"{name} {VAL_METRICS[key]}")
    loss_ax.set(xlabel="step", ylabel="weighted Hungarian loss", title="loss")
    loss_ax.legend(fontsize=8)
    if with_metrics:
        axes[0, 1].set(xlabel="epoch", ylabel="AUC (0..100)", title="validation pose accuracy")
        axes[0, 1].legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", metavar="NAME=METRICS.jsonl",
                        help="runs to draw, e.g. fused=runs/synpick_lite/metrics.jsonl; a run trained "
                             "in stages: NAME=first.jsonl,second.jsonl")
    parser.add_argument("--out", required=True, help="PNG file to write")


def run(args: argparse.Namespace) -> int:
    runs = {}
    for item in args.runs:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            print(f"motpose plot-training: expected NAME=METRICS.jsonl, got {item!r}")
            return 2
        try:
            runs[name] = chain_metrics([read_metrics(p) for p in path.split(",")])
        except ValueError as exc:
            print(f"motpose plot-training: {exc}")
            return 2
    print(f"wrote {plot_training_curves(runs, args.out)}")
    return 0
