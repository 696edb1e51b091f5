"""Variants of `motpose fit-roi-head` on one detector's maps, collected once: each variant fits the
RoI head (fresh, or continued from the checkpoint's) with its own settings and is scored on the
held-out splits (`roi_stage.score_roi_head`). Prints one line per variant and split; `--out` writes
the rows as JSON.

    tools/research/roi_stage_sweep.py runs/ab_roihead_x4/step1200.pt --data data/ab_faces/train_pick3 \\
        --val data/ab_faces_test/test_pick3 --variant frobenius: \\
        --variant "ploss:rotation_loss=ploss;weights=5,2,100,1"
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.model.criterion import SetCriterion
from motpose_core.model.matcher import HungarianMatcher
from motpose_core.model.roi_head import RoIHead
from motpose_core.train.roi_stage import (
    StageConfig,
    collect_maps,
    describe,
    fit_roi_head,
    score_roi_head,
    split_dataset,
    with_roi_head,
)

FIELDS = {field.name: field.type for field in dataclasses.fields(StageConfig)}


def variant(text: str) -> tuple[str, bool, dict]:
    """'name:key=value;...' -> (name, fresh head?, StageConfig overrides); `head` = fresh | checkpoint."""
    name, _, rest = text.partition(":")
    fresh, overrides = True, {}
    for item in filter(None, rest.split(";")):
        key, _, value = item.partition("=")
        if key == "head":
            fresh = value == "fresh"
        elif key == "weights":
            overrides[key] = tuple(float(v) for v in value.split(","))
        elif key in FIELDS:
            overrides[key] = type(getattr(StageConfig(), key))(value)
        else:
            raise SystemExit(f"roi_stage_sweep: unknown setting {key!r} in {text!r}")
    return name, fresh, overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--data", nargs="+", required=True)
    parser.add_argument("--val", nargs="+", required=True)
    parser.add_argument("--stride", type=int, default=1)
    parser.add_argument("--variant", action="append", required=True,
                        help="name:key=value;... (StageConfig fields, e.g. rotation_loss=ploss, "
                             "weights=5,2,100,1; head=fresh|checkpoint, default fresh)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    variants = [variant(v) for v in args.variant]
    device = torch.device("cpu")
    model, _, _ = load_checkpoint(args.checkpoint)
    model = with_roi_head(model.float())
    start = {k: v.clone() for k, v in model.roi_head.state_dict().items()}
    catalog = load_catalog()
    min_visib = StageConfig().min_visib
    frames = collect_maps(model, split_dataset(args.data, model, catalog, args.stride, min_visib), device)
    held = {folder: collect_maps(model, split_dataset([folder], model, catalog, 1, min_visib), device)
            for folder in args.val}
    rows = []
    for name, fresh, overrides in variants:
        # the checkpoint's readers are fitted
        cfg = StageConfig(**{**overrides, "translation": model.cfg.roi_translation,
                             "depth": model.cfg.roi_depth, "classes": model.cfg.roi_class})
        cfg.validate()
        criterion = SetCriterion.from_catalog(catalog, HungarianMatcher(), rotation_half_turns=True,
                                              roi_rotation=cfg.rotation_loss, image_size=model.cfg.image_size)
        torch.manual_seed(cfg.seed)
        if fresh:
            channels = model.roi_head.box_reader.reduce.in_channels
            model.roi_head = RoIHead.from_config(channels, model.cfg)
        else:
            model.roi_head.load_state_dict(start)
        log = fit_roi_head(model, frames, criterion, cfg, device)
        for folder, maps in held.items():
            row = score_roi_head(model, maps, cfg.box_noise, device)
            print(f"{name} {folder}: {describe(row)}", flush=True)
            rows.append({"variant": name, "fresh": fresh,
                         "settings": dataclasses.asdict(cfg), "split": folder, "last_losses": log[-1], **row})
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
