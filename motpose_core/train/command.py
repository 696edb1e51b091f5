"""`motpose train --config config/synpick_lite.yaml`: train MOTPose from a YAML config.

Multi-GPU: `torchrun --nproc_per_node G -m motpose_ros.cli train --config ...` (one process per GPU;
the batch size in the config is per process). Command-line options override single config fields.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import yaml

from motpose_core.catalog import CatalogError
from motpose_core.checkpoint import CheckpointError
from motpose_core.train.config import ConfigError, TrainConfig, load_train_config, train_config_from_dict
from motpose_core.train.distributed import env_dist_info
from motpose_core.yamlfile import load_yaml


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
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="set_fields",
                        help="overrides any config field, VALUE in YAML (e.g. --set data.val_holdout=0.03 "
                             "--set optim.monitor=val_add_or_adds_auc); repeatable")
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
    for item in args.set_fields:
        set_field(data, item)
    return train_config_from_dict(data, cfg.source)


def set_field(data: dict[str, Any], item: str) -> None:
    """Apply one `--set section.field=value` to the config mapping `data` (VALUE parsed as YAML)."""
    name, sep, text = item.partition("=")
    if not sep or not name:
        raise ConfigError(f"--set {item!r}: expected FIELD=VALUE, e.g. optim.lr=1e-4")
    try:
        value = load_yaml(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {name}: VALUE is not valid YAML ({exc})") from exc
    *sections, key = name.split(".")
    node = data
    for depth, section in enumerate(sections):
        node = node.get(section)
        if not isinstance(node, dict):
            raise ConfigError(f"--set {name}: {'.'.join(sections[:depth + 1])} is not a config section")
    node[key] = value


def run(args: argparse.Namespace) -> int:
    from motpose_core.data.reader import DataError
    from motpose_core.train.engine import train

    try:
        cfg = apply_overrides(load_train_config(args.config), args)
        result = train(cfg, resume=args.resume, progress=not args.no_progress, init_from=args.init_from)
    except (ConfigError, CatalogError, CheckpointError, DataError, FloatingPointError) as exc:
        print(f"motpose train: {exc}", file=sys.stderr)
        return 2
    if result.history and env_dist_info().is_main:
        last = result.history[-1]
        print(f"trained {result.epochs_run} epochs; best {cfg.optim.monitor} {result.best_metric:.4g} at "
              f"epoch {result.best_epoch}; last train loss {last['train']['loss']:.4g}"
              f"{' (stopped early)' if result.stopped_early else ''}; checkpoints in {result.out_dir}")
    return 0
