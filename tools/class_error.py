"""DETR's class_error of checkpoints on the frames of a data folder: the percentage of the matched
queries (Hungarian matching, as in training) whose top class, no-object included, is wrong.
The first thing to check when a model trained from scratch detects little.

    .venv/bin/python tools/class_error.py models/motpose_lite.pt --data data/synpick_lite/train_pick3 \\
        --sequences 6 --out results/class_error_train.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.data.dataset import WindowDataset
from motpose_core.data.reader import find_sequences, read_sequence
from motpose_core.model.criterion import class_error
from motpose_core.model.matcher import HungarianMatcher


@torch.no_grad()
def checkpoint_class_error(path: str, sequences: list, stride: int) -> dict:
    """Mean class_error over the windows of `sequences` (every `stride`-th start) for one checkpoint."""
    model, cfg, _ = load_checkpoint(path)
    model = model.float().eval()
    data = WindowDataset(sequences, window=cfg.window, stride=stride, image_size=cfg.image_size,
                         catalog=load_catalog(), min_visib=0.3)
    matcher, errors = HungarianMatcher(), []
    for i in range(len(data)):
        images, targets = data[i]
        K = torch.stack([t["K"] for t in targets])[None]  # (1, T, 3, 3)
        out = model(images[None], K, aux=False)
        ((src, tgt),) = matcher(out, [targets[-1]])
        errors.append(class_error(out["pred_logits"][0, src], targets[-1]["labels"][tgt]).item())
    return {"checkpoint": path, "windows": len(data), "class_error": float(np.mean(errors))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--data", required=True, help="a split folder (or one sequence)")
    parser.add_argument("--sequences", type=int, default=6, help="the first N sequences")
    parser.add_argument("--stride", type=int, default=8, help="every N-th window start")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    catalog = load_catalog()
    sequences = [read_sequence(p, catalog=catalog) for p in find_sequences(args.data)[:args.sequences]]
    rows = [checkpoint_class_error(c, sequences, args.stride) for c in args.checkpoints]
    for row in rows:
        print(f"{row['checkpoint']}: class_error {row['class_error']:.1f} % over {row['windows']} windows")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"data": args.data, "sequences": [str(s.path) for s in sequences],
                                        "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
