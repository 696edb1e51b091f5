"""`motpose pretrain`: train the detector's ResNet trunk on dense targets over generated scenes, and
write it as a torchvision-named state dict that `model.pretrained` loads.

The paper starts from ImageNet weights; these machines have none, and a trunk trained from scratch
inside the detector sees few images per hour (the transformer, matcher and heads cost most of each
step). Here the trunk and a light dense head (`model.dense_trunk.DenseTrunk`) learn per-pixel class
and normalised object coordinates (`data.dense_targets`, from depth + mask_visib + pose) on single
frames, many per second. Then:

    motpose pretrain --config config/pretrain_lite.yaml
    motpose train --config config/synpick_lite.yaml --set model.pretrained=runs/pretrain_lite/trunk.pt

Output folder: `trunk.pt` (the trunk's state dict, torchvision names, GroupNorm), `trunk.json` (what
the trunk is and how it was made), `trunk_dense_head.pt` (the dense head, `DenseFPN` names, which the
detector's `model.dense_map_pretrained` loads for `model.roi_map: dense`), `last.pt` (everything
`--resume` needs: weights, optimiser, step, RNG), `metrics.jsonl` (training losses and the
diagnostics of `eval.dense` on the test splits). Every file is rewritten every `checkpoint_every`
steps and when the run ends or its `--minutes` budget runs out, so a stopped run leaves a usable
trunk. With `keep_trunks` the trunk of every evaluation also stays as `trunk_step<N>.pt` +
`trunk_step<N>.json` (+ its dense head), to pick the step by its diagnostics. `model.init_trunk`
starts from an existing trunk (your data after the shipped trunk's); with `optim.train_trunk: false`
only the dense head learns, fitted to that trunk as it is.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from motpose_core.catalog import CatalogError, ObjectCatalog, load_catalog
from motpose_core.data.dataset import WindowDataset, collate_windows
from motpose_core.data.reader import DataError
from motpose_core.device import resolve_device
from motpose_core.eval.dense import DenseScores
from motpose_core.model.backbone import load_torchvision_weights
from motpose_core.model.criterion import dense_losses
from motpose_core.model.dense_trunk import DenseTrunk
from motpose_core.model.preprocess import normalize_images
from motpose_core.precision import autocast, autocast_dtype, precision_name
from motpose_core.torchfile import read_torch_file
from motpose_core.train.command import set_field
from motpose_core.train.config import ConfigError
from motpose_core.train.engine import MetricsLog, read_splits, rng_state, seed_everything, set_rng_state
from motpose_core.train.pretrain_config import (
    DENSE_STRIDE,
    PretrainConfig,
    load_pretrain_config,
    pretrain_config_from_dict,
)

TRUNK, LAST_FILE, METRICS_FILE = "trunk", "last.pt", "metrics.jsonl"  # the trunk: TRUNK.pt + TRUNK.json
DENSE_HEAD_SUFFIX = "_dense_head.pt"  # the dense head beside each trunk file


@dataclass
class PretrainResult:
    out_dir: Path
    step: int
    trunk: Path
    diagnostics: dict[str, float | int] | None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="pretraining YAML (e.g. config/pretrain_lite.yaml)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT_DIR/last.pt")
    parser.add_argument("--out-dir", help="output folder (overrides out_dir)")
    parser.add_argument("--data-root", help="dataset folder (overrides data.root)")
    parser.add_argument("--device", help="cpu | cuda | cuda:N (overrides device)")
    parser.add_argument("--steps", type=int, help="overrides optim.steps (the schedule's length)")
    parser.add_argument("--minutes", type=float, help="stop after this much wall time (the trunk and "
                        "last.pt are written first; --resume continues)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="set_fields",
                        help="overrides any config field, VALUE in YAML (e.g. --set optim.lr=5e-4); "
                             "repeatable")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = _with_overrides(load_pretrain_config(args.config), args)
        if args.minutes is not None and not args.minutes > 0:
            raise ConfigError(f"--minutes must be positive, got {args.minutes}")
        result = pretrain(cfg, resume=args.resume, minutes=args.minutes, progress=not args.no_progress)
    except (ConfigError, CatalogError, DataError, FloatingPointError) as exc:
        print(f"motpose pretrain: {exc}", file=sys.stderr)
        return 2
    done = "finished" if result.step >= cfg.optim.steps else "stopped (--resume continues)"
    print(f"pretraining {done} at step {result.step} of {cfg.optim.steps}; trunk: {result.trunk}")
    if result.diagnostics:
        print("test diagnostics: " + json.dumps(result.diagnostics))
    return 0


def _with_overrides(cfg: PretrainConfig, args: argparse.Namespace) -> PretrainConfig:
    data = cfg.to_dict()
    for value, *path in ((args.out_dir, "out_dir"), (args.data_root, "data", "root"),
                         (args.device, "device"), (args.steps, "optim", "steps")):
        if value is not None:
            node = data
            for key in path[:-1]:
                node = node[key]
            node[path[-1]] = value
    for item in args.set_fields:
        set_field(data, item)
    return pretrain_config_from_dict(data, cfg.source)


def pretrain(cfg: PretrainConfig, resume: bool = False, minutes: float | None = None,
             progress: bool = True) -> PretrainResult:
    """Run (or continue) the pretraining of `cfg`; see the module docstring for what it writes."""
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device)
    dtype = autocast_dtype(cfg.optim.precision, device)
    catalog = load_catalog(cfg.data.catalog)
    seed_everything(cfg.seed)
    model = _model(cfg, catalog).to(device)
    trained = [param for param in model.parameters() if param.requires_grad]
    optimizer = torch.optim.AdamW(trained, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    step = _resume(out / LAST_FILE, cfg, model, optimizer) if resume else 0
    train_set = _train_set(cfg, catalog)
    if len(train_set) < cfg.optim.batch_size:
        raise ConfigError(f"{cfg.source}: optim.batch_size: {cfg.optim.batch_size} is more than the "
                          f"{len(train_set)} training images under {cfg.data.root}")
    test_set = _test_set(cfg, catalog)
    symmetric = torch.tensor([catalog[i].symmetric for i in catalog.ids], dtype=torch.bool,
                             device=device)  # (C,) per class index
    scaler = torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)
    log = MetricsLog(out / METRICS_FILE)
    log.write({"type": "start", "step": step, "precision": precision_name(dtype), "device": str(device),
               "train_images": len(train_set), "test_frames": len(test_set[1]) if test_set else 0})
    started = time.monotonic()
    deadline = None if minutes is None else started + 60.0 * minutes

    def finished() -> bool:
        return step >= cfg.optim.steps or (deadline is not None and time.monotonic() >= deadline)

    diagnostics = None
    bar = tqdm(total=cfg.optim.steps, initial=step, desc="pretrain", unit="step", disable=not progress,
               dynamic_ncols=True)
    while not finished():
        for images, targets in _loader(train_set, cfg, device, epoch_seed=cfg.seed + step):
            losses = _train_step(model, optimizer, scaler, images, targets, symmetric, cfg, step,
                                 device, dtype)
            step += 1
            bar.update(1)
            bar.set_postfix(cls=f"{losses['loss_dense_cls']:.3f}",
                            coords=f"{losses['loss_dense_coords']:.3f}")
            elapsed = round(time.monotonic() - started, 2)
            log.write({"type": "step", "step": step, "time_s": elapsed, **losses})
            if test_set and (step % cfg.eval_every == 0 or step == cfg.optim.steps):
                diagnostics = evaluate_trunk(model, *test_set, catalog, cfg.data.min_visib, device, dtype)
                log.write({"type": "eval", "step": step, **diagnostics})
                bar.write(f"step {step}: " + ", ".join(f"{k} {v:.3g}" for k, v in diagnostics.items()))
                if cfg.keep_trunks:
                    _write_trunk(out, f"trunk_step{step}", cfg, model, step, diagnostics)
            if finished():
                break
            if step % cfg.checkpoint_every == 0:
                _save(out, cfg, model, optimizer, step, diagnostics)
    bar.close()
    _save(out, cfg, model, optimizer, step, diagnostics)
    return PretrainResult(out, step, out / f"{TRUNK}.pt", diagnostics)


def _model(cfg: PretrainConfig, catalog: ObjectCatalog) -> DenseTrunk:
    """The trunk + dense head; the trunk loaded from `model.init_trunk` and frozen without `train_trunk`."""
    m = cfg.model
    model = DenseTrunk(m.backbone, m.backbone_norm, m.backbone_stages, catalog.num_classes)
    if m.init_trunk is not None:
        try:
            load_torchvision_weights(model.body, m.init_trunk)
        except (FileNotFoundError, ValueError) as exc:
            raise ConfigError(f"{cfg.source}: model.init_trunk: {exc}") from exc
    model.body.requires_grad_(cfg.optim.train_trunk)
    return model


def _train_set(cfg: PretrainConfig, catalog: ObjectCatalog) -> WindowDataset:
    sequences = read_splits(cfg.data.root, cfg.data.train_splits, catalog, cfg.source)
    return WindowDataset(sequences, window=1, image_size=cfg.model.image_size, catalog=catalog,
                         min_visib=cfg.data.min_visib, augment=cfg.data.augment, dense_stride=DENSE_STRIDE)


def _test_set(cfg: PretrainConfig, catalog: ObjectCatalog) -> tuple[WindowDataset, list[int]] | None:
    """The diagnostic frames: every `test_stride`-th frame, at most `max_test_frames`, evenly spread."""
    d = cfg.data
    if not d.test_splits:
        return None
    root = d.test_root or d.root
    sequences = read_splits(root, d.test_splits, catalog, cfg.source,
                            field="data.test_root" if d.test_root else "data.root")
    dataset = WindowDataset(sequences, window=1, stride=d.test_stride, image_size=cfg.model.image_size,
                            catalog=catalog, dense_stride=DENSE_STRIDE)
    count = min(len(dataset), d.max_test_frames)
    return dataset, np.linspace(0, len(dataset) - 1, count).round().astype(int).tolist()


def _loader(dataset: WindowDataset, cfg: PretrainConfig, device: torch.device, epoch_seed: int) -> DataLoader:
    generator = torch.Generator().manual_seed(epoch_seed)
    return DataLoader(dataset, batch_size=cfg.optim.batch_size, shuffle=True, drop_last=True,
                      collate_fn=collate_windows, num_workers=cfg.workers, generator=generator,
                      pin_memory=device.type == "cuda")


def lr_factor(step: int, cfg: PretrainConfig) -> float:
    """Linear warm-up over `warmup_steps`, then cosine decay to 1 % at `steps`."""
    o = cfg.optim
    if step < o.warmup_steps:
        return (step + 1) / o.warmup_steps
    frac = (step - o.warmup_steps) / max(o.steps - o.warmup_steps, 1)
    return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * min(frac, 1.0)))


def _stacked(targets: list[list[dict[str, torch.Tensor]]], key: str, device: torch.device) -> torch.Tensor:
    return torch.stack([frames[0][key] for frames in targets]).to(device)  # (B, ...)


def _train_step(model: DenseTrunk, optimizer: torch.optim.Optimizer, scaler: torch.amp.GradScaler,
                images: torch.Tensor, targets: list[list[dict]], symmetric: torch.Tensor, cfg: PretrainConfig,
                step: int, device: torch.device, dtype: torch.dtype | None) -> dict[str, float]:
    """One optimiser step on a batch of single-frame windows: images (B, 1, 3, H, W) in [0, 1]."""
    model.train()
    for group in optimizer.param_groups:
        group["lr"] = cfg.optim.lr * lr_factor(step, cfg)
    with autocast(device, dtype):
        logits, coords = model(normalize_images(images[:, 0].to(device)))  # (B, h, w, C+1), (B, h, w, 3)
    labels = _stacked(targets, "dense_labels", device).long()  # (B, h, w)
    losses = dense_losses(logits, coords, labels, _stacked(targets, "dense_coords", device),
                          _stacked(targets, "dense_coord_mask", device), symmetric)
    weights = cfg.loss
    total = weights.dense_cls * losses["loss_dense_cls"] + weights.dense_coords * losses["loss_dense_coords"]
    if not torch.isfinite(total):
        raise FloatingPointError(f"pretraining loss is not finite at step {step + 1}: "
                                 f"{ {k: float(v.detach()) for k, v in losses.items()} } (lower optim.lr?)")
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(total).backward()
    if cfg.optim.clip > 0:
        scaler.unscale_(optimizer)
        nn.utils.clip_grad_norm_(optimizer.param_groups[0]["params"], cfg.optim.clip)  # the trained ones
    scaler.step(optimizer)
    scaler.update()
    return {k: float(v.detach()) for k, v in losses.items()} | {"loss": float(total.detach())}


@torch.no_grad()
def evaluate_trunk(model: DenseTrunk, dataset: WindowDataset, indices: list[int], catalog: ObjectCatalog,
                   min_visib: float, device: torch.device,
                   dtype: torch.dtype | None) -> dict[str, float | int]:
    """The `eval.dense` diagnostics of the model over the frames `dataset[indices]`."""
    model.eval()
    scores = DenseScores()
    for i in indices:
        images, targets = dataset[i]  # (1, 3, H, W), [dict]
        with autocast(device, dtype):
            logits, coords = model(normalize_images(images.to(device)))  # (1, h, w, C+1), (1, h, w, 3)
        numpy_targets = {k: v.numpy() for k, v in targets[0].items() if k.startswith("dense_")}
        scores.add(dataset.frames(i)[0], logits[0].argmax(-1).cpu().numpy(), coords[0].float().cpu().numpy(),
                   numpy_targets, catalog, min_visib)
    return scores.summary()


def _save(out: Path, cfg: PretrainConfig, model: DenseTrunk, optimizer: torch.optim.Optimizer, step: int,
          diagnostics: dict[str, Any] | None) -> None:
    """Write the trunk, its description and the resume state (each file replaced atomically)."""
    _write_trunk(out, TRUNK, cfg, model, step, diagnostics)
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
             "config": json.dumps(cfg.to_dict()), "rng": rng_state()}
    _replace(out / LAST_FILE, lambda path: torch.save(state, path))


def _write_trunk(out: Path, name: str, cfg: PretrainConfig, model: DenseTrunk, step: int,
                 diagnostics: dict[str, Any] | None) -> None:
    """Write the trunk as `out/<name>.pt` (torchvision names), its dense head as
    `<name>_dense_head.pt` (DenseFPN names) and their description as `<name>.json`."""
    weights, head = out / f"{name}.pt", out / f"{name}{DENSE_HEAD_SUFFIX}"
    for module, path in ((model.body, weights), (model.fpn, head)):
        state = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
        _replace(path, lambda partial, state=state: torch.save(state, partial))
    info = {"backbone": cfg.model.backbone, "backbone_norm": cfg.model.backbone_norm,
            "backbone_stages": cfg.model.backbone_stages, "image_size": list(cfg.model.image_size),
            "step": step, "steps": cfg.optim.steps, "data_root": cfg.data.root,
            "train_splits": cfg.data.train_splits, "init_trunk": cfg.model.init_trunk,
            "train_trunk": cfg.optim.train_trunk, "dense_head": str(head), "diagnostics": diagnostics,
            "use": f"model.pretrained: {weights} with backbone {cfg.model.backbone}, "
                   f"backbone_norm group, backbone_stages {cfg.model.backbone_stages}"}
    _replace(out / f"{name}.json", lambda path: path.write_text(json.dumps(info, indent=2) + "\n"))


def _replace(path: Path, write: Any) -> None:
    partial = path.with_name(path.name + ".partial")
    write(partial)
    partial.replace(path)


def _resume(path: Path, cfg: PretrainConfig, model: DenseTrunk, optimizer: torch.optim.Optimizer) -> int:
    """Load `last.pt` into the model and optimiser; return its step. The stored model section must
    be the configured one (a different trunk cannot continue)."""
    state = read_torch_file(path, f"--resume state (an earlier run with out_dir {path.parent} writes "
                            f"{LAST_FILE})", ConfigError)
    try:
        stored = json.loads(state["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"--resume: {path}: not a pretraining {LAST_FILE} ({exc})") from exc
    if stored.get("model") != cfg.to_dict()["model"]:
        raise ConfigError(f"--resume: {path} holds model {stored.get('model')}, the config asks for "
                          f"{cfg.to_dict()['model']}")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    set_rng_state(state["rng"])
    return int(state["step"])
