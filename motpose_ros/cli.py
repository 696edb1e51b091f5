"""The `motpose` command line: one entry point, one module per sub-command.

Each command module defines `add_arguments(parser)` and `run(args) -> int`; it is imported only when
its command runs, so `motpose generate` never imports rclpy and `motpose --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "generate": ("motpose_core.synth.command", "generate SynPick-style bin-picking sequences"),
    "train": ("motpose_core.train.command", "train a MOTPose model from a YAML config"),
    "pretrain": ("motpose_core.train.pretrain", "train a backbone trunk on dense targets (model.pretrained)"),
    "fit-roi-head": ("motpose_core.train.roi_stage",
                     "fit the RoI pose head (model.roi_head) on a trained detector held fixed"),
    "export": ("motpose_core.export", "make a shippable fp16 checkpoint from a training checkpoint"),
    "plot-training": ("motpose_core.train.curves", "draw training curves from metrics.jsonl logs"),
    "evaluate": ("motpose_core.eval.command", "evaluate a checkpoint or a BOP results CSV"),
    "ablation": ("motpose_core.eval.ablation", "evaluate a set of checkpoints as the paper's Table VI"),
    "bag": ("motpose_ros.offline.bag.command", "bag tools: convert sequences into rosbag2 (MCAP) bags"),
    "replay": ("motpose_ros.offline.replay", "run the model over a bag and write a result bag and CSV"),
    "bench": ("motpose_ros.offline.bench", "measure speed: model, fusion, node latency, replay, generation"),
    "demo": ("motpose_ros.offline.demo",
             "replay the sample bags through the node and write an overlay video"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="motpose", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] not in COMMANDS:
        parser.parse_args(argv)
        parser.print_help()
        return 2
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    sub = argparse.ArgumentParser(prog=f"motpose {name}", description=COMMANDS[name][1])
    module.add_arguments(sub)
    args = sub.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
