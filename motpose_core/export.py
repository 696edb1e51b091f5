"""`motpose export`: turn a training checkpoint (best.pt / last.pt) into a shippable one: fp16
weights, the model config and the training summary, without optimiser state (a few times smaller)
and without the training-only dense head (`model.dense_stride`: inference never runs it; the
DenseFPN of `model.roi_map: dense` stays, as inference reads it).

`--precision` (auto | fp32 | bf16 | fp16, `motpose_core.precision`) records the compute precision
the checkpoint is shipped for as `extra["precision"]`; the default `auto` leaves the choice to the
hardware, as a checkpoint without the entry. The stored weight dtype does not depend on it (fp16,
or fp32 with `--fp32`): the weights are loaded as fp32 and autocast lowers the compute.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from motpose_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from motpose_core.model.motpose import MOTPose
from motpose_core.precision import PRECISIONS, check_precision


def export_checkpoint(src: str | Path, dst: str | Path, half: bool = True, precision: str = "auto") -> Path:
    """Write the weights, config and `extra` of `src` to `dst` (float16 unless `half` is False), with
    `precision` recorded as `extra["precision"]`; a precision outside PRECISIONS is a ValueError."""
    check_precision(precision)
    model, cfg, extra = load_checkpoint(src)
    if cfg.dense_stride:
        cfg = dataclasses.replace(cfg, dense_stride=0)
        inference = MOTPose(cfg, load_pretrained=False)
        state = {k: v for k, v in model.state_dict().items() if not k.startswith("dense_head.")}
        inference.load_state_dict(state, strict=True)
        model = inference
    extra = {**extra, "exported_from": str(src), "precision": precision}
    return save_checkpoint(dst, model, cfg, extra, half=half)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", type=Path, help="checkpoint written by `motpose train`")
    parser.add_argument("out", type=Path, help="the checkpoint to ship, e.g. models/motpose_lite.pt")
    parser.add_argument("--fp32", action="store_true", help="keep float32 weights")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS,
                        help="compute precision to record for inference (auto: bf16 where the CPU / GPU "
                             "has bf16 units, else fp32); the stored weights stay fp16 (fp32 with --fp32)")


def run(args: argparse.Namespace) -> int:
    try:
        out = export_checkpoint(args.source, args.out, half=not args.fp32, precision=args.precision)
    except CheckpointError as exc:
        print(f"motpose export: {exc}")
        return 2
    weights = "fp32" if args.fp32 else "fp16"
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB, {weights} weights, precision {args.precision})")
    return 0
