"""Printing evaluation results in the paper's table layouts, and writing the JSON and the curve plot.

Tables: I (per object AUC of ADD-S / ADD(-S), also @0.1d, with the mean row), II and III
(cardinality error and false negatives per split, x10^-2), IV (box AP / AR), VI (ablation).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

SPLIT_LABELS = {"move3": "Move", "pick3": "Targeted pick", "pick_bad": "Untargeted pick"}
SPLIT_ORDER = ("move3", "pick3", "pick_bad")
POSE_HEADERS = ("ADD-S", "ADD(-S)", "ADD-S@0.1d", "ADD(-S)@0.1d")
POSE_KEYS = ("adds", "add_or_adds", "adds_01d", "add_or_adds_01d")


def _split_base(split: str) -> str:
    for prefix in ("test_", "train_", "val_"):
        if split.startswith(prefix):
            return split[len(prefix):]
    return split


def split_label(split: str) -> str:
    """The paper's name for a SynPick split (test_move3 -> Move), else the split's own name."""
    return SPLIT_LABELS.get(_split_base(split), split)


def _split_sort_key(split: str) -> tuple[int, str]:
    base = _split_base(split)
    return (SPLIT_ORDER.index(base) if base in SPLIT_ORDER else len(SPLIT_ORDER), split)


def _table(headers: list[str], rows: list[list[str]], title: str) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]

    def line(cells: list[str]) -> str:
        padded = (c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True)))
        return " | ".join(padded)

    rule = "-+-".join("-" * w for w in widths)
    return "\n".join([title, line(headers), rule, *(line(r) for r in rows)])


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def format_pose_table(result: Mapping, title: str = "Table I: AUC of ADD-S / ADD(-S) per object") -> str:
    """Per object (symmetric ids marked *), the mean row and the pooled all-instances row."""
    pose = result["pose"]
    rows = [[f"{r['obj_id']}{'*' if r['symmetric'] else ''}", *(_num(r[k], ".1f") for k in POSE_KEYS),
             str(r["instances"])] for r in pose["per_object"]]
    rows.append(["Mean", *(_num(pose["mean"][k], ".1f") for k in POSE_KEYS), ""])
    pooled = pose["all"]
    rows.append(["All instances", *(_num(pooled[k], ".1f") for k in POSE_KEYS), str(pooled["instances"])])
    return _table(["Obj. ID", *POSE_HEADERS, "GT"], rows, title) + "\n* symmetric objects (ADD(-S) = ADD-S)"


def _splits(cardinality: Mapping) -> list[str]:
    return sorted((s for s in cardinality if s != "all"), key=_split_sort_key)


def format_set_table(results: Mapping[str, Mapping], key: str, title: str) -> str:
    """One row per method, one column per split plus All: `key` ('ce' or 'fn') x10^-2."""
    splits: list[str] = []
    for res in results.values():
        splits += [s for s in _splits(res["cardinality"]) if s not in splits]
    splits.sort(key=_split_sort_key)
    rows = []
    for name, res in results.items():
        card = res["cardinality"]
        cells = [_num(None if s not in card or card[s][key] is None else 100 * card[s][key], ".2f")
                 for s in [*splits, "all"]]
        rows.append([name, *cells])
    return _table(["Method", *(split_label(s) for s in splits), "All"], rows, title)


def format_coco_table(results: Mapping[str, Mapping]) -> str:
    """Table IV: box AP@[.5:.95], AP@.5, AP@.75, AR@[.5:.95] per method."""
    rows = [[name, *(_num(res["coco"][k], ".3f") for k in ("AP", "AP50", "AP75", "AR"))]
            for name, res in results.items()]
    return _table(["Method", "AP", "AP@[IoU=0.50]", "AP@[IoU=0.75]", "AR"], rows,
                  "Table IV: bounding box accuracy (AP, AR @[IoU=0.50:0.95])")


def format_ablation_table(results: Mapping[str, Mapping]) -> str:
    """Table VI: mean AUC of ADD-S and ADD(-S) per checkpoint."""
    rows = [[name, _num(res["pose"]["mean"]["adds"], ".1f"), _num(res["pose"]["mean"]["add_or_adds"], ".1f")]
            for name, res in results.items()]
    return _table(["Method", "AUC of ADD-S", "AUC of ADD(-S)"], rows, "Table VI: ablation")


def format_report(result: Mapping, name: str = "MOTPose") -> str:
    """Everything `motpose evaluate` prints: Tables I-IV, and the informed-detection rows if present."""
    set_results = {name: result}
    if "informed" in result:
        set_results[f"{name} (informed)"] = result["informed"]
    frames = result["frames"]
    parts = [
        f"Evaluated {frames['evaluated']} of {frames['total']} frames in {frames['sequences']} sequences "
        f"(first {result['settings']['skip_first']} frames of each skipped, visibility >= "
        f"{result['settings']['min_visib']:.0%}).",
        format_pose_table(result),
        format_set_table(set_results, "ce", "Table II: cardinality error [x10^-2]"),
        format_set_table(set_results, "fn", "Table III: false negatives [x10^-2]"),
        format_coco_table({name: result}),
    ]
    return "\n\n".join(parts)


def write_json(path: str | Path, data: Mapping) -> None:
    """Write results as JSON (strict: no NaN / inf)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


def plot_accuracy_curves(results: Mapping[str, Mapping], path: str | Path) -> None:
    """PNG of accuracy vs threshold (0..0.1 m) for ADD-S and ADD(-S), one line pair per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, key, label in zip(axes, ("adds", "add_or_adds"), ("ADD-S", "ADD(-S)"), strict=True):
        for name, res in results.items():
            curve = res["pose"]["curve"]
            auc = res["pose"]["all"][key]
            ax.plot([100 * x for x in curve["thresholds_m"]], curve[key], label=f"{name} (AUC {auc:.1f})")
        ax.set_xlabel(f"{label} threshold [cm]")
        ax.set_title(f"Accuracy-threshold curve, {label}")
        ax.set_xlim(0, 10)
        ax.set_ylim(0, 1)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    axes[0].set_ylabel("accuracy (all instances)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
