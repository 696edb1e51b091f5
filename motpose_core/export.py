"""`motpose export`: turn a training checkpoint (best.pt / last.pt) into a shippable one: fp16
weights, the model config and the training summary, without optimiser state (a few times smaller)
and without the training-only dense head (`model.dense_stride`: inference never runs it)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from motpose_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from motpose_core.model.motpose import MOTPose


def export_checkpoint(src: str | Path, dst: str | Path, half: bool = True) -> Path:
    """Write the weights, config and `extra` of `src` to `dst` (float16 unless `half` is False)."""
    model, cfg, extra = load_checkpoint(src)
    if cfg.dense_stride:
        cfg = dataclasses.replace(cfg, dense_stride=0)
        inference = MOTPose(cfg, load_pretrained=False)
        state = {k: v for k, v in model.state_dict().items() if not k.startswith("dense_head.")}
        inference.load_state_dict(state, strict=True)
        model = inference
    return save_checkpoint(dst, model, cfg, {**extra, "exported_from": str(src)}, half=half)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", type=Path, help="checkpoint written by `motpose train`")
    parser.add_argument("out", type=Path, help="the checkpoint to ship, e.g. models/motpose_lite.pt")
    parser.add_argument("--fp32", action="store_true", help="keep float32 weights")


def run(args: argparse.Namespace) -> int:
    try:
        out = export_checkpoint(args.source, args.out, half=not args.fp32)
    except CheckpointError as exc:
        print(f"motpose export: {exc}")
        return 2
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0
