"""Gradient sizes per head of a checkpoint on one training batch, after the training's clipping,
next to AdamW's eps: a parameter whose gradients sit at or below eps is updated at a fraction of
the learning rate. Built like a training step (the checkpoint's own training config: loss weights,
clip, all-frames supervision) on the first sequences of a split, without an optimiser step.

    .venv/bin/python tools/research/grad_scales.py runs/synpick_lite_single_stage3/best.pt \\
        --data data/synpick_lite/train_pick3 --out out/grad_scales_single.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.data.dataset import WindowDataset, collate_windows
from motpose_core.data.reader import find_sequences, read_sequence
from motpose_core.train.config import ConfigError, stored_train_config
from motpose_core.train.engine import build_criterion, compute_losses, prepare_batch

HEADS = ("heads.class_embed", "heads.bbox_embed", "heads.keypoint_embed", "pose_heads.rotation_embed",
         "pose_heads.translation_embed")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a checkpoint written by motpose train (with its training config)")
    parser.add_argument("--data", required=True, help="a training split folder")
    parser.add_argument("--sequences", type=int, default=8)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    torch.manual_seed(0)
    model, mcfg, extra = load_checkpoint(args.checkpoint)
    try:
        cfg = stored_train_config(args.checkpoint, extra)
    except ConfigError as exc:
        parser.error(str(exc))
    catalog = load_catalog()
    seqs = [read_sequence(p, catalog=catalog) for p in find_sequences(args.data)[:args.sequences]]
    data = WindowDataset(seqs, window=mcfg.window, stride=8, image_size=mcfg.image_size, catalog=catalog,
                         min_visib=0.3)
    batch = [data[i] for i in range(0, len(data), max(1, len(data) // cfg.optim.batch_size))]
    images, K, targets = prepare_batch(collate_windows(batch[:cfg.optim.batch_size]), torch.device("cpu"))
    model = model.float().train()
    criterion = build_criterion(cfg, catalog)
    losses = compute_losses(model, criterion, images, K, targets, cfg.loss.all_frames, None)
    losses["loss"].backward()
    params = [p for p in model.parameters() if p.requires_grad]
    total = float(torch.nn.utils.clip_grad_norm_(params, float("inf")))
    factor = min(1.0, cfg.optim.clip / total) if cfg.optim.clip > 0 else 1.0
    rows = []
    for head in HEADS:
        grads = torch.cat([p.grad.abs().flatten() for n, p in model.named_parameters()
                           if n.startswith(head) and p.grad is not None]) * factor
        rows.append({"head": head, "median": float(grads.median()), "p90": float(grads.quantile(0.9)),
                     "below_eps": float((grads < cfg.optim.eps).float().mean())})
    print(f"total gradient norm {total:.2f}, clip {cfg.optim.clip} -> x{factor:.2e}; "
          f"AdamW eps {cfg.optim.eps:.0e}")
    for r in rows:
        print(f"{r['head']:32s} |grad| median {r['median']:.1e}, p90 {r['p90']:.1e}, "
              f"{100 * r['below_eps']:.0f} % below eps")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        terms = {k: float(v.detach()) for k, v in losses.items()}
        args.out.write_text(json.dumps({"checkpoint": args.checkpoint, "data": args.data, "total_norm": total,
                                        "clip_factor": factor, "eps": cfg.optim.eps, "losses": terms,
                                        "heads": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
