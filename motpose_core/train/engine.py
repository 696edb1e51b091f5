"""The training loop: windows -> MOTPose -> Hungarian loss -> AdamW, with validation and checkpoints.

`train(cfg)` runs the whole schedule: per epoch one pass over the training windows (or
`optim.steps_per_epoch` steps), a validation pass (loss terms, plus whatever `validate_fn` returns),
`last.pt` every epoch (with `keep_checkpoints` also `step<N>.pt`) and `best.pt` when the monitored
metric improves, early stopping after `optim.patience` epochs without improvement, one JSON line per
epoch (and every `log_every` steps) in `metrics.jsonl`. Checkpoints are `motpose_core.checkpoint`
files (loadable for inference) with a `training` entry (optimiser, scheduler, grad scaler, RNG
states, epoch) for `resume`.
Under torchrun every process trains on its shard (DistributedSampler) inside DistributedDataParallel;
rank 0 alone writes files.
"""

from __future__ import annotations

import json
import math
import random
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset
from tqdm import tqdm

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import read_checkpoint, read_checkpoint_payload, save_checkpoint
from motpose_core.device import resolve_device
from motpose_core.model.criterion import SetCriterion
from motpose_core.model.matcher import HungarianMatcher
from motpose_core.model.motpose import MOTPose
from motpose_core.precision import autocast, autocast_dtype
from motpose_core.train import distributed
from motpose_core.train.config import ConfigError, TrainConfig

# validate_fn(model, cfg, epoch) -> extra validation metrics (e.g. ADD(-S) AUC); runs on rank 0.
ValidateFn = Callable[[nn.Module, TrainConfig, int], dict[str, float]]
MAIN_TERMS = ("loss", "loss_ce", "loss_bbox", "loss_giou", "loss_kp", "loss_cr", "loss_t", "loss_rot",
              "loss_temporal", "loss_enc_cls", "loss_enc_bbox", "loss_enc_giou", "loss_dense_cls",
              "loss_dense_coords", "loss_reader_kp", "loss_half_turn", "loss_roi_bbox", "loss_roi_giou",
              "loss_roi_rot", "loss_roi_half_turn", "loss_roi_trans", "loss_roi_depth",
              "loss_roi_cls", "class_error")
DENSE_HEAD_PREFIX = "dense_head."  # the training-only dense head (model.dense_stride)
BACKBONE_PREFIX = "backbone.body."  # the ResNet trunk; its 1x1 projection trains at the full lr
# the pose path of optim.lr_pose
POSE_PREFIXES = ("roi.", "keypoint_reader.", "heads.keypoint_embed.", "pose_heads.", "half_turn_head.",
                 "roi_head.")


@dataclass
class TrainResult:
    """What `train` leaves behind (the model is the unwrapped module of this process)."""

    model: nn.Module
    out_dir: Path
    epochs_run: int  # epochs completed, counting those before a resume
    best_epoch: int
    best_metric: float | None
    stopped_early: bool
    history: list[dict[str, Any]] = field(default_factory=list)


# ---- building blocks -------------------------------------------------------------------------------

def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def build_criterion(cfg: TrainConfig, catalog) -> SetCriterion:
    lo = cfg.loss
    if catalog.num_classes != cfg.model.num_classes:
        raise ConfigError(f"{cfg.source}: model.num_classes: {cfg.model.num_classes} differs from the "
                          f"{catalog.num_classes} objects of the catalogue {catalog.source}")
    matcher = HungarianMatcher(lo.match_class, lo.match_bbox, lo.match_giou)
    return SetCriterion.from_catalog(catalog, matcher, lo.weights, lo.model_points, lo.eos_coef,
                                     lo.cr_min_edge, lo.rotation_half_turns, lo.roi_rotation,
                                     cfg.model.image_size)


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with parameter groups: the ResNet trunk at lr_backbone, the rest at lr (DETR); with
    `lr_pose` the pose path (POSE_PREFIXES) at that lr."""
    backbone, pose, rest = [], [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        if name.startswith(BACKBONE_PREFIX):
            backbone.append(param)
        elif cfg.optim.lr_pose is not None and name.startswith(POSE_PREFIXES):
            pose.append(param)
        else:
            rest.append(param)
    groups = [{"params": rest, "lr": cfg.optim.lr}]
    if pose:
        groups.append({"params": pose, "lr": cfg.optim.lr_pose})
    if backbone and cfg.optim.lr_backbone > 0:
        groups.append({"params": backbone, "lr": cfg.optim.lr_backbone})
    elif backbone:
        for param in backbone:
            param.requires_grad_(False)
    return torch.optim.AdamW(groups, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay, eps=cfg.optim.eps)


def lr_factor(step: int, steps_per_epoch: int, cfg: TrainConfig) -> float:
    """Multiplier of the base lr after `step` optimiser steps: warm-up, then step / cosine / none."""
    o = cfg.optim
    warm = min(1.0, (step + 1) / o.warmup_steps) if o.warmup_steps > 0 else 1.0
    if o.schedule == "step":
        return warm * o.gamma ** ((step // steps_per_epoch) // o.lr_drop)
    if o.schedule == "cosine":
        total = max(1, o.epochs * steps_per_epoch)
        return warm * 0.5 * (1.0 + math.cos(math.pi * min(step, total) / total))
    return warm


def build_scheduler(optimizer: torch.optim.Optimizer, steps_per_epoch: int,
                    cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """A per-step LambdaLR (its state dict is just counters, so it resumes exactly)."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, steps_per_epoch, cfg))


def prepare_batch(batch: tuple[torch.Tensor, list[list[dict]]], device: torch.device):
    """collate_windows output -> images (B, T, 3, H, W), K (B, T, 3, 3), targets on device.

    The targets are a list over the T frames of the window of lists over the B windows; the
    last entry belongs to the frame the model's main outputs are for.
    """
    images, targets = batch
    K = torch.stack([torch.stack([torch.as_tensor(f["K"]) for f in window]) for window in targets])
    per_frame = [[{k: v.to(device, non_blocking=True) for k, v in window[t].items() if torch.is_tensor(v)}
                  for window in targets] for t in range(images.shape[1])]
    return images.to(device, non_blocking=True), K.float().to(device), per_frame


def compute_losses(model: nn.Module, criterion: SetCriterion, images: torch.Tensor, K: torch.Tensor,
                   targets: list[list[dict]], all_frames: bool, dtype: torch.dtype | None) -> dict:
    """Forward under autocast and the criterion in fp32; `targets` as `prepare_batch` returns them."""
    with autocast(images.device, dtype):
        outputs = model(images, K, all_frames=all_frames, boxes=[t["boxes"] for t in targets[-1]])
    return criterion(outputs, targets[-1], targets[:-1] if all_frames else None, targets)


def check_finite(losses: dict[str, torch.Tensor]) -> None:
    if not torch.isfinite(losses["loss"]):
        terms = ", ".join(f"{k}={v.item():.4g}" for k, v in losses.items() if k in MAIN_TERMS)
        raise FloatingPointError(f"training diverged: non-finite loss ({terms}); "
                                 "lower optim.lr or optim.clip")


def main_terms(losses: dict[str, torch.Tensor]) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in losses.items() if k in MAIN_TERMS}


class StepRunner:
    """One optimiser step: forward under autocast, fp32 loss, scaled backward, clipping, AdamW step."""

    def __init__(self, model: nn.Module, criterion: SetCriterion, optimizer: torch.optim.Optimizer,
                 scheduler, device: torch.device, cfg: TrainConfig) -> None:
        self.model, self.criterion, self.optimizer, self.scheduler = model, criterion, optimizer, scheduler
        self.device = device
        self.dtype = autocast_dtype(cfg.optim.precision, device)
        self.scaler = torch.amp.GradScaler(device.type, enabled=self.dtype == torch.float16)
        self.clip = cfg.optim.clip
        self.all_frames = cfg.loss.all_frames
        self.params = [p for p in model.parameters() if p.requires_grad]

    def __call__(self, images: torch.Tensor, K: torch.Tensor, targets: list[list[dict]]) -> dict[str, float]:
        self.model.train()
        self.criterion.train()
        losses = compute_losses(self.model, self.criterion, images, K, targets, self.all_frames, self.dtype)
        check_finite(losses)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(losses["loss"]).backward()
        if self.clip > 0:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.params, self.clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        return main_terms(losses)


# ---- data ----------------------------------------------------------------------------------------

def _limit(dataset: Dataset, count: int | None) -> Dataset:
    n = len(dataset)
    if count is None or count >= n:
        return dataset
    return Subset(dataset, np.linspace(0, n - 1, count).round().astype(int).tolist())


def read_splits(data_root: str | Path, splits: list[str], catalog, source: str,
                field: str = "data.root") -> list:
    """Every sequence of the named split folders under `data_root`, in folder order; a missing or
    empty split raises ConfigError naming the config `source` and its `field`."""
    from motpose_core.data.reader import find_sequences, read_sequence

    sequences = []
    for split in splits:
        root = Path(data_root) / split
        if not root.is_dir():
            raise ConfigError(f"{source}: {field}: {root} is not a folder (generate data with "
                              f"`motpose generate` or set {field} and the split names)")
        paths = find_sequences(root)
        if not paths:
            raise ConfigError(f"{source}: {field}: no sequences under {root}")
        sequences += [read_sequence(p, split=split, min_visib=0.0, catalog=catalog) for p in paths]
    return sequences


def split_sequences(cfg: TrainConfig, catalog) -> tuple[list, list]:
    """(training, validation) sequences: the split folders, minus the last `val_holdout` of the
    sequences of every training split (so validation covers every action)."""
    d = cfg.data
    val_seqs = read_splits(d.root, d.val_splits, catalog, cfg.source) if d.val_splits else []
    train_seqs = []
    for split in d.train_splits:
        seqs = read_splits(d.root, [split], catalog, cfg.source)
        held = round(len(seqs) * d.val_holdout)
        if held and held < len(seqs):
            seqs, val_seqs = seqs[:-held], val_seqs + seqs[-held:]
        train_seqs += seqs
    return train_seqs, val_seqs


def build_datasets(cfg: TrainConfig, catalog, sequences: tuple[list, list] | None = None
                   ) -> tuple[Dataset, Dataset | None]:
    """Training and validation WindowDatasets of `split_sequences` (read here unless given). With
    a dense head (`model.dense_stride`, or `roi_map: dense`) the training windows carry its targets
    (validation runs the model in eval mode, without the dense losses)."""
    from motpose_core.data.dataset import WindowDataset

    d = cfg.data
    train_seqs, val_seqs = sequences if sequences is not None else split_sequences(cfg, catalog)

    def windows(sequences: list, stride: int, limit: int | None, what: str, augment: bool,
                dense_stride: int = 0) -> Dataset:
        try:
            ds = WindowDataset(sequences, window=cfg.window, stride=stride, image_size=cfg.image_size,
                               catalog=catalog, min_visib=d.min_visib, augment=augment,
                               dense_stride=dense_stride)
        except ValueError as exc:
            raise ConfigError(f"{cfg.source}: model.window: no {what} window under {d.root} ({exc})") from exc
        return _limit(ds, limit)

    train_ds = windows(train_seqs, d.stride, d.max_train_windows, "training", d.augment,
                       cfg.model.dense_target_stride)
    val_ds = windows(val_seqs, d.val_stride, d.max_val_windows, "validation", False) if val_seqs else None
    return train_ds, val_ds


def build_loader(dataset: Dataset, cfg: TrainConfig, info: distributed.DistInfo, shuffle: bool,
                 device: torch.device, collate_fn: Callable | None = None,
                 random_length: bool = False) -> DataLoader:
    """Batches of `optim.batch_size` windows of this process's shard (collate_windows by default);
    with `random_length` each batch's windows are cut to one random length 1..T (RandomLengthCollate)."""
    from motpose_core.data.dataset import RandomLengthCollate, collate_windows

    collate_fn = collate_windows if collate_fn is None else collate_fn
    if random_length and cfg.window > 1:
        collate_fn = RandomLengthCollate(collate_fn, cfg.window)
    sampler = DistributedSampler(dataset, num_replicas=info.world_size, rank=info.rank, shuffle=shuffle,
                                 seed=cfg.seed)
    return DataLoader(dataset, batch_size=cfg.optim.batch_size, sampler=sampler, collate_fn=collate_fn,
                      num_workers=cfg.workers, persistent_workers=cfg.workers > 0,
                      pin_memory=device.type == "cuda")


# ---- checkpoints ---------------------------------------------------------------------------------

def rng_state() -> dict[str, Any]:
    """Torch / CUDA / numpy / Python RNG states as tensors and plain types (weights_only safe)."""
    _, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state = {"torch": torch.get_rng_state(), "numpy_keys": torch.from_numpy(keys.astype(np.int64)),
             "numpy_pos": int(pos), "numpy_has_gauss": int(has_gauss), "numpy_cached": float(cached),
             "python": [int(version), list(internal), gauss]}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), state["numpy_pos"],
                         state["numpy_has_gauss"], state["numpy_cached"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_training_checkpoint(path: Path, model: nn.Module, cfg: TrainConfig, extra: dict[str, Any],
                             training: dict[str, Any] | None) -> None:
    """A motpose_core.checkpoint file (+ a `training` entry with optimiser / scheduler / RNG state)."""
    save_checkpoint(path, model, cfg.model, extra, training=training)


def read_training_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """(model state dict, extra, training state) of a `last.pt`; names the file when it cannot resume."""
    state, _, extra, payload = read_checkpoint_payload(path)
    if "training" not in payload:
        raise ConfigError(f"{path}: has no training state (only last.pt checkpoints can be resumed)")
    return state, extra, payload["training"]


# ---- loops ---------------------------------------------------------------------------------------

class MetricsLog:
    """metrics.jsonl in the output folder (rank 0 only): one JSON object per line."""

    def __init__(self, path: Path | None) -> None:
        self.path = path

    def write(self, record: dict[str, Any]) -> None:
        if self.path is not None:
            with self.path.open("a") as f:
                f.write(json.dumps(record) + "\n")


def _mean(records: Iterable[dict[str, float]]) -> dict[str, float]:
    records = list(records)
    if not records:
        return {}
    return {k: float(np.mean([r[k] for r in records if k in r])) for k in records[0]}


def train_one_epoch(runner: StepRunner, loader: DataLoader, epoch: int, steps: int, log: MetricsLog,
                    log_every: int, global_step: int, show: bool) -> tuple[dict[str, float], int]:
    """Run `steps` optimiser steps; returns the mean loss terms and the new global step count."""
    records = []
    bar = tqdm(total=steps, desc=f"epoch {epoch}", disable=not show, dynamic_ncols=True, leave=False)
    for i, batch in enumerate(loader):
        if i >= steps:
            break
        images, K, targets = prepare_batch(batch, runner.device)
        terms = runner(images, K, targets)
        records.append(terms)
        global_step += 1
        bar.update(1)
        bar.set_postfix({k.removeprefix("loss_") if k != "loss" else k: f"{v:.3f}" for k, v in terms.items()})
        if log_every and global_step % log_every == 0:
            log.write({"type": "step", "epoch": epoch, "step": global_step,
                       "lr": runner.optimizer.param_groups[0]["lr"], **terms})
    bar.close()
    return distributed.reduce_mean(_mean(records), runner.device), global_step


@torch.no_grad()
def evaluate_loss(model: nn.Module, criterion: SetCriterion, loader: DataLoader, device: torch.device,
                  dtype: torch.dtype | None, all_frames: bool = False) -> dict[str, float]:
    """Mean loss terms over the validation windows (averaged over the data-parallel group)."""
    model.eval()
    criterion.eval()
    records = []
    for batch in loader:
        images, K, targets = prepare_batch(batch, device)
        records.append(main_terms(compute_losses(model, criterion, images, K, targets, all_frames, dtype)))
    return distributed.reduce_mean(_mean(records), device)


def _improved(value: float, best: float | None, mode: str) -> bool:
    return best is None or (value < best if mode == "min" else value > best)


@dataclass
class StopState:
    """Early-stopping bookkeeping, saved in last.pt."""

    best: float | None = None
    best_epoch: int = -1
    bad_epochs: int = 0

    def update(self, value: float, epoch: int, mode: str) -> bool:
        """Record this epoch's monitored value; True when it is the best so far."""
        if _improved(value, self.best, mode):
            self.best, self.best_epoch, self.bad_epochs = float(value), epoch, 0
            return True
        self.bad_epochs += 1
        return False


class Trainer:
    """Owns the model, loss, optimiser, schedule, loaders and output folder of one training run."""

    def __init__(self, cfg: TrainConfig, datasets: tuple[Dataset, Dataset | None] | None = None,
                 validate_fn: ValidateFn | None = None, progress: bool = True,
                 collate_fn: Callable | None = None) -> None:
        self.cfg = cfg
        device = resolve_device(cfg.device)
        self.info = distributed.init_distributed(device)
        self.device = distributed.process_device(device, self.info)
        seed_everything(cfg.seed + self.info.rank)
        catalog = load_catalog(cfg.data.catalog, cfg.data.models_dir)
        val_seqs: list = []
        if datasets is None:
            train_seqs, val_seqs = split_sequences(cfg, catalog)
            datasets = build_datasets(cfg, catalog, (train_seqs, val_seqs))
        train_ds, val_ds = datasets
        if validate_fn is None and cfg.data.val_pose_metrics and val_seqs:
            from motpose_core.train.validation import pose_validator

            validate_fn = pose_validator(val_seqs, catalog, cfg.data.val_score_threshold)
        self.train_loader = build_loader(train_ds, cfg, self.info, True, self.device, collate_fn,
                                         cfg.data.random_window_length)
        self.val_loader = None
        if val_ds is not None:
            self.val_loader = build_loader(val_ds, cfg, self.info, False, self.device, collate_fn)
        self.steps = len(self.train_loader)
        if cfg.optim.steps_per_epoch is not None:
            self.steps = min(self.steps, cfg.optim.steps_per_epoch)
        if self.steps == 0:
            raise ConfigError(f"{cfg.source}: data: the training set has no windows")
        self.model = MOTPose(cfg.model).to(self.device)
        self.criterion = build_criterion(cfg, catalog).to(self.device)
        self.optimizer = build_optimizer(self.model, cfg)
        self.scheduler = build_scheduler(self.optimizer, self.steps, cfg)
        net: nn.Module = self.model
        if self.info.enabled:
            ids = [self.device.index] if self.device.type == "cuda" else None
            # a one-frame batch (random window lengths) leaves the fusion modules without gradients
            net = DistributedDataParallel(self.model, device_ids=ids,
                                          find_unused_parameters=cfg.data.random_window_length)
        self.net = net
        self.runner = StepRunner(net, self.criterion, self.optimizer, self.scheduler, self.device, cfg)
        self.validate_fn = validate_fn
        self.out_dir = Path(cfg.out_dir)
        self.log = MetricsLog(self.out_dir / "metrics.jsonl" if self.info.is_main else None)
        self.show = progress and self.info.is_main
        self.start_epoch = 0
        self.stop = StopState()
        self.init_from: str | None = None

    def init_weights(self, path: str | Path) -> None:
        """Start from the weights of a checkpoint (a training or a shipped one) whose model config
        equals the configured one; optimiser, schedule, epochs and early stopping start afresh.
        `dense_stride` may differ: the training-only dense head then starts at its initialisation,
        or the checkpoint's is left out."""
        state, ckpt_cfg, _ = read_checkpoint(path)
        ours, theirs = self.cfg.model.to_dict(), ckpt_cfg.to_dict()
        free = ("pretrained", "dense_stride", "dense_map_pretrained")
        differ = sorted(k for k in ours if k not in free and ours[k] != theirs.get(k))
        if differ:
            details = ", ".join(f"{k}: {theirs.get(k)!r} vs {ours[k]!r}" for k in differ)
            raise ConfigError(f"{path}: its model config differs from {self.cfg.source} ({details})")
        if ours["dense_stride"] == theirs["dense_stride"]:
            self.model.load_state_dict(state)
        else:  # every key but the dense head's is in both (the configs agree on the rest)
            kept = {k: v for k, v in state.items() if not k.startswith(DENSE_HEAD_PREFIX)}
            self.model.load_state_dict(kept, strict=False)
        self.init_from = str(path)

    def resume(self, path: str | Path) -> None:
        """Continue from a last.pt: weights, optimiser, schedule, scaler, RNG, epoch, early stopping."""
        state, _, training = read_training_state(path)
        try:
            self.model.load_state_dict(state)
            self.optimizer.load_state_dict(training["optimizer"])
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(f"{path}: does not match the configured model ({exc})") from exc
        self.scheduler.load_state_dict(training["scheduler"])
        if training.get("scaler"):
            self.runner.scaler.load_state_dict(training["scaler"])
        self.start_epoch = int(training["epoch"]) + 1
        self.stop = StopState(training["best"], int(training["best_epoch"]), int(training["bad_epochs"]))
        if self.info.is_main:
            set_rng_state(training["rng"])
        else:
            seed_everything(self.cfg.seed + self.info.rank + self.start_epoch)

    def validate(self, epoch: int,
                 train_terms: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
        """(validation metrics, the metrics early stopping watches: validation, else training)."""
        val_terms: dict[str, float] = {}
        if self.val_loader is not None:
            val_terms = evaluate_loss(self.net, self.criterion, self.val_loader, self.device,
                                      self.runner.dtype, self.cfg.loss.all_frames)
        if self.validate_fn is not None and self.info.is_main:
            val_terms.update(self.validate_fn(self.model, self.cfg, epoch))
        watched = val_terms if (self.val_loader is not None or self.validate_fn is not None) else train_terms
        if self.info.is_main and self.cfg.optim.monitor not in watched:
            raise ConfigError(f"{self.cfg.source}: optim.monitor: '{self.cfg.optim.monitor}' is not among "
                              f"the validation metrics {sorted(watched)}")
        return val_terms, watched

    def save(self, epoch: int, record: dict[str, Any], best: bool) -> None:
        extra = {"epoch": epoch, "metrics": {"train": record["train"], "val": record["val"]},
                 "train_config": self.cfg.to_dict(), "init_from": self.init_from}
        training = {"epoch": epoch, "optimizer": self.optimizer.state_dict(),
                    "scheduler": self.scheduler.state_dict(), "scaler": self.runner.scaler.state_dict(),
                    "rng": rng_state(), "best": self.stop.best, "best_epoch": self.stop.best_epoch,
                    "bad_epochs": self.stop.bad_epochs}
        save_training_checkpoint(self.out_dir / "last.pt", self.model, self.cfg, extra, training)
        if best:
            save_training_checkpoint(self.out_dir / "best.pt", self.model, self.cfg, extra, None)
        if self.cfg.keep_checkpoints:
            path = self.out_dir / f"step{record['step']}.pt"
            save_training_checkpoint(path, self.model, self.cfg, extra | {"step": record["step"]}, None)

    def fit(self) -> TrainResult:
        cfg, info = self.cfg, self.info
        if info.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        global_step = self.start_epoch * self.steps
        history, stopped, epoch = [], False, self.start_epoch - 1
        for epoch in range(self.start_epoch, cfg.optim.epochs):
            t0 = time.perf_counter()
            self.train_loader.sampler.set_epoch(epoch)
            train_terms, global_step = train_one_epoch(self.runner, self.train_loader, epoch, self.steps,
                                                       self.log, cfg.log_every, global_step, self.show)
            val_terms, watched = self.validate(epoch, train_terms)
            value = watched.get(cfg.optim.monitor, math.nan)
            best = info.is_main and self.stop.update(value, epoch, cfg.optim.monitor_mode)
            record = {"type": "epoch", "epoch": epoch, "step": global_step,
                      "lr": self.optimizer.param_groups[0]["lr"],
                      "time_s": round(time.perf_counter() - t0, 3),
                      "train": train_terms, "val": val_terms, "best_epoch": self.stop.best_epoch,
                      "best": self.stop.best}
            history.append(record)
            if info.is_main:
                self.log.write(record)
                self.save(epoch, record, best)
            stop = info.is_main and 0 < cfg.optim.patience <= self.stop.bad_epochs
            if distributed.broadcast_flag(stop, self.device):
                stopped = True
                break
        distributed.barrier()
        if not history and info.is_main:
            warnings.warn(f"no epoch ran (resumed at epoch {self.start_epoch} of {cfg.optim.epochs})",
                          stacklevel=2)
        return TrainResult(self.model, self.out_dir, epoch + 1, self.stop.best_epoch, self.stop.best, stopped,
                           history)


def train(cfg: TrainConfig, resume: str | Path | None = None, validate_fn: ValidateFn | None = None,
          datasets: tuple[Dataset, Dataset | None] | None = None, progress: bool = True,
          collate_fn: Callable | None = None, init_from: str | Path | None = None) -> TrainResult:
    """Train as configured; `datasets` (train, val) with their `collate_fn` replace reading `cfg.data`.
    `resume` continues an interrupted run (a last.pt); `init_from` starts a new run from the weights
    of a checkpoint (fine-tuning, or a second schedule after a first)."""
    if resume is not None and init_from is not None:
        raise ConfigError("train: give either resume or init_from, not both")
    trainer = Trainer(cfg, datasets, validate_fn, progress, collate_fn)
    if init_from is not None:
        trainer.init_weights(init_from)
    if resume is not None:
        trainer.resume(resume)
    return trainer.fit()
