"""Gradient sizes per head of a checkpoint on one training batch, after the training's clipping,
next to AdamW's eps: a parameter whose gradients sit at or below eps is updated at a fraction of
the learning rate. Built like a training step (the checkpoint's own training config: loss weights,
clip, all-frames supervision) on the first sequences of a split, without an optimiser step.
`--terms` adds, per weighted loss term, its gradient norm over the whole model and at each head
(before clipping): which term steers a head.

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
from motpose_core.model.criterion import LOGGED_METRICS, base_term
from motpose_core.train.config import ConfigError, stored_train_config
from motpose_core.train.engine import build_criterion, compute_losses, prepare_batch

HEADS = ("heads.class_embed", "heads.bbox_embed", "heads.keypoint_embed", "pose_heads.rotation_embed",
         "pose_heads.translation_embed")


def term_gradients(model: torch.nn.Module, losses: dict[str, torch.Tensor],
                   weights: dict[str, float]) -> list[dict]:
    """Per weighted loss term, its decoder layers' auxiliary copies (`loss_kp_0`, ...) included: its
    gradient norm over all trainable parameters and per head in HEADS."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    parts: dict[str, list[torch.Tensor]] = {}
    for key, value in losses.items():
        if key not in LOGGED_METRICS and value.requires_grad:
            parts.setdefault(base_term(key, weights), []).append(value)
    out = []
    for term, weight in weights.items():
        if weight == 0 or term not in parts:
            continue
        value = torch.stack(parts[term]).sum()
        grads = torch.autograd.grad(value * weight, [p for _, p in named], retain_graph=True,
                                    allow_unused=True)
        sq = {n: float(g.float().pow(2).sum())
              for (n, _), g in zip(named, grads, strict=True) if g is not None}
        out.append({"term": term, "weight": weight, "model": sum(sq.values()) ** 0.5,
                    "heads": {h: sum(v for n, v in sq.items() if n.startswith(h)) ** 0.5 for h in HEADS}})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a checkpoint written by motpose train (with its training config)")
    parser.add_argument("--data", required=True, help="a training split folder")
    parser.add_argument("--sequences", type=int, default=8)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--terms", action="store_true", help="also each weighted loss term's gradient norms")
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
    terms = term_gradients(model, losses, criterion.weights.per_term()) if args.terms else []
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
    for t in terms:
        heads = ", ".join(f"{h.split('.')[-1]} {n:.1e}" for h, n in t["heads"].items() if n > 0)
        print(f"{t['term']:14s} x{t['weight']:<5g} gradient norm {t['model']:.2e}; {heads or 'no head'}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        values = {k: float(v.detach()) for k, v in losses.items()}
        args.out.write_text(json.dumps({"checkpoint": args.checkpoint, "data": args.data, "total_norm": total,
                                        "clip_factor": factor, "eps": cfg.optim.eps, "losses": values,
                                        "heads": rows, "terms": terms}, indent=2) + "\n")


if __name__ == "__main__":
    main()
