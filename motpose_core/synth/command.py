"""`motpose generate`: write SynPick-style sequences (all six SynPick splits unless --split is given)."""

from __future__ import annotations

import argparse
import os
import sys

from motpose_core.catalog import CatalogError
from motpose_core.synth.config import (
    LOOKS,
    SPLITS,
    GeneratorConfig,
    GeneratorConfigError,
    parse_resolution,
)
from motpose_core.synth.generate import generate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="dataset folder; sequences go to OUT/<split>/NNNNNN")
    parser.add_argument("--split", nargs="+", choices=list(SPLITS), metavar="NAME",
                        help=f"splits to write (default: all of {', '.join(SPLITS)})")
    parser.add_argument("--sequences", type=int, default=None,
                        help="sequences per split (default: SynPick's 240 per train, 60 per test split)")
    parser.add_argument("--frames", type=int, default=GeneratorConfig.frames,
                        help="frames per sequence (15 fps)")
    parser.add_argument("--seed", type=int, default=0, help="base seed; each sequence derives its own")
    parser.add_argument("--resolution", default="640x480", help="WIDTHxHEIGHT (the lite config uses 320x240)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="parallel worker processes (default: one per CPU core)")
    parser.add_argument("--objects", type=int, default=None,
                        help="objects per scene (default: drawn until ~7 litres, as SynPick)")
    parser.add_argument("--camera-height", type=float, default=GeneratorConfig.camera_height_m,
                        help="camera distance above the tote floor, metres")
    parser.add_argument("--fov", type=float, default=GeneratorConfig.fov_deg,
                        help="horizontal field of view, degrees")
    parser.add_argument("--camera-tilt", type=float, default=GeneratorConfig.camera_tilt_deg,
                        help="camera angle from vertical, degrees")
    parser.add_argument("--models-dir", default=None,
                        help="a BOP models/ folder (models_info.json, obj_NNNNNN.ply): real sizes and meshes")
    looks = parser.add_mutually_exclusive_group()
    looks.add_argument("--look", choices=LOOKS, default=GeneratorConfig.look,
                       help="how proxies look: faces = every face its own glyph over the class texture "
                            "(default); tinted = the same, each face also tinted its own colour; marked = "
                            "one corner mark per face (the d8 pair's data and earlier marked pairs); plain = "
                            "the class texture on every face")
    looks.add_argument("--plain-proxies", action="store_const", const="plain", dest="look",
                       help="the same as --look plain (the data of the lite models shipped before the "
                            "marked pair)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the sequences an interrupted run of the same command finished (same seed, "
                             "look, frames and resolution) and generate the rest")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = GeneratorConfig(resolution=parse_resolution(args.resolution), frames=args.frames,
                              objects=args.objects, seed=args.seed, camera_height_m=args.camera_height,
                              fov_deg=args.fov, camera_tilt_deg=args.camera_tilt, models_dir=args.models_dir,
                              look=args.look)
        if args.sequences is not None and args.sequences < 1:
            raise GeneratorConfigError(f"sequences: must be >= 1, got {args.sequences}")
        if args.workers < 1:
            raise GeneratorConfigError(f"workers: must be >= 1, got {args.workers}")
        results = generate(cfg, args.out, args.split, args.sequences, args.workers,
                           progress=not args.no_progress, resume=args.resume)
    except (GeneratorConfigError, CatalogError) as exc:
        print(f"motpose generate: {exc}", file=sys.stderr)
        return 2
    written = [r for r in results if not r.kept]
    kept = f"; kept {len(results) - len(written)} finished ones" if args.resume else ""
    print(f"wrote {len(written)} sequences, {sum(r.frames for r in written)} frames to {args.out}{kept}")
    return 0
