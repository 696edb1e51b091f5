"""`motpose train --config config/synpick_lite.yaml`: train MOTPose from a YAML config.

Multi-GPU: `torchrun --nproc_per_node G -m motpose_ros.cli train --config ...` (one process per GPU;
the batch size in the config is per process). Command-line options override single config fields.
"""

from __future__ import annotations

import argparse
import sys

from motpose_core.catalog import CatalogError
from motpose_core.checkpoint import CheckpointError
from motpose_core.train.config import ConfigError, TrainConfig, load_train_config, train_config_from_dict
from motpose_core.train.distributed import env_dist_info


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="training YAML (e.g. config/synpick_lite.yaml)")
    parser.add_argument("--resume", metavar="PATH", help="continue from a last.pt written by an earlier run")
    parser.add_argument("--init-from", metavar="PATH",
                        help="start from the weights of a checkpoint with the same model config (fresh "
                             "optimiser and schedule: fine-tuning, or a second schedule)")
    parser.add_argument("--out-dir", help="output folder (overrides out_dir)")
    parser.add_argument("--data-root", help="dataset folder (overrides data.root)")
    parser.add_argument("--device", help="cpu | cuda | cuda:N (overrides device)")
    parser.add_argument("--epochs", type=int, help="overrides optim.epochs")
    parser.add_argument("--patience", type=int, help="overrides optim.patience (0: no early stopping)")
    parser.add_argument("--workers", type=int, help="overrides workers")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def apply_overrides(cfg: TrainConfig, args: argparse.Namespace) -> TrainConfig:
    """The config with the command-line overrides applied (validated like the file)."""
    data = cfg.to_dict()
    if args.out_dir is not None:
        data["out_dir"] = args.out_dir
    if args.data_root is not None:
        data["data"]["root"] = args.data_root
    if args.device is not None:
        data["device"] = args.device
    if args.epochs is not None:
        data["optim"]["epochs"] = args.epochs
    if args.patience is not None:
        data["optim"]["patience"] = args.patience
    if args.workers is not None:
        data["workers"] = args.workers
    return train_config_from_dict(data, cfg.source)


def run(args: argparse.Namespace) -> int:
    from motpose_core.data.reader import DataError
    from motpose_core.train.engine import train

    try:
        cfg = apply_overrides(load_train_config(args.config), args)
        result = train(cfg, resume=args.resume, progress=not args.no_progress, init_from=args.init_from)
    except (ConfigError, CatalogError, CheckpointError, DataError) as exc:
        print(f"motpose train: {exc}", file=sys.stderr)
        return 2
    if result.history and env_dist_info().is_main:
        last = result.history[-1]
        print(f"trained {result.epochs_run} epochs; best {cfg.optim.monitor} {result.best_metric:.4g} at "
              f"epoch {result.best_epoch}; last train loss {last['train']['loss']:.4g}"
              f"{' (stopped early)' if result.stopped_early else ''}; checkpoints in {result.out_dir}")
    return 0
