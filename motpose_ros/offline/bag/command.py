"""`motpose bag ...`: bag tools. `motpose bag convert <sequence or split dir> <out dir>` writes one
rosbag2 MCAP bag per sequence (see `motpose_ros.offline.bag.convert` for the topics)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from motpose_core.catalog import CatalogError, load_catalog
from motpose_ros.offline.bag.convert import DEFAULT_START_TIME, ConvertError, convert, parse_start_time
from motpose_ros.offline.bag.writer import OutputExistsError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bag_command", metavar="BAG_COMMAND", required=True)
    conv = sub.add_parser("convert", help="convert SynPick-format sequences into rosbag2 MCAP bags")
    conv.add_argument("source", type=Path, help="a sequence folder or a split folder of sequences")
    conv.add_argument("out", type=Path, help="folder that receives one bag per sequence (<split>_<scene>)")
    conv.add_argument(
        "--compressed",
        action="store_true",
        help="store the images as sensor_msgs/CompressedImage (the source JPEG bytes)",
    )
    conv.add_argument(
        "--start-time",
        default=DEFAULT_START_TIME,
        help=f"stamp of frame 0 in seconds since the epoch (default {DEFAULT_START_TIME})",
    )
    conv.add_argument("--name", help="bag name instead of <split>_<scene> (one sequence only)")
    conv.add_argument("--catalog", type=Path, help="object catalogue YAML (default config/objects/ycbv.yaml)")
    conv.add_argument("--overwrite", action="store_true", help="replace existing bags")
    conv.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from motpose_core.data.reader import DataError

    try:
        catalog = load_catalog(args.catalog)
        start_ns = parse_start_time(args.start_time)
        bags = convert(
            args.source,
            args.out,
            args.compressed,
            start_ns,
            catalog,
            args.name,
            args.overwrite,
            progress=not args.no_progress,
        )
    except (ConvertError, DataError, CatalogError, OutputExistsError) as exc:
        print(f"motpose bag convert: error: {exc}", file=sys.stderr)
        return 1
    for bag in bags:
        print(f"{bag.path}: {bag.frames} frames written")
    print(f"{len(bags)} bag(s), {sum(b.frames for b in bags)} frames written")
    return 0
