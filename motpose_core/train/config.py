"""The training configuration: a dataclass tree read from YAML and validated on load.

`load_train_config(path)` reads `config/synpick_*.yaml` style files with `yamlfile.read_config_yaml` (a
file may start from another with `base: other.yaml`); sections
`model` (a `ModelConfig`), `data`, `optim`, `loss` and top-level run settings. Unknown keys and bad values
raise `ConfigError` naming the file and the dotted field, e.g. `synpick_lite.yaml: optim.lr: must be a
positive number, got -1`. Defaults are the paper's setting (Implementation Details).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from motpose_core.model.config import ModelConfig
from motpose_core.model.criterion import ROI_ROTATION_LOSSES, LossWeights
from motpose_core.precision import PRECISIONS
from motpose_core.yamlfile import read_config_yaml

SCHEDULES = ("step", "cosine", "none")
# validation metric names of earlier versions -> today's (val_add_s_auc read as ADD-S; it is ADD(-S))
RENAMED_METRICS = {"val_add_s_auc": "val_add_or_adds_auc"}
MONITOR_MODES = ("min", "max")


class ConfigError(ValueError):
    """A training config is invalid; the message names the file and the field."""


@dataclass
class DataConfig:
    """Where the sequences are and how training windows are cut from them."""

    root: str = "data/synpick"  # dataset folder holding the split folders
    train_splits: list[str] = field(default_factory=lambda: ["train_pick3", "train_move3", "train_pick_bad"])
    val_splits: list[str] = field(default_factory=list)  # validation split folders (may be empty)
    val_holdout: float = 0.05  # fraction of each training split held out for validation (its last sequences)
    catalog: str | None = None  # object catalogue YAML; null = config/objects/ycbv.yaml
    models_dir: str | None = None  # BOP models/ folder (models_info.json, meshes) or null
    image_size: tuple[int, int] | None = None  # (W, H); null = the model's image_size (must agree)
    window: int | None = None  # T; null = the model's window (must agree)
    stride: int = 1  # step between the first frames of consecutive training windows
    val_stride: int = 8  # the same for validation windows
    min_visib: float = 0.3  # objects less visible than this are not targets
    augment: bool = False  # photometric jitter of training windows (the paper names no augmentation)
    # Cut each training batch's windows to one random length 1..T (consecutive frames, the last one
    # supervised), so a fused model also learns its outputs with fewer past frames: at the first frame
    # of a sequence and after a buffer reset (data.RandomLengthCollate). Off in the paper's recipe.
    random_window_length: bool = False
    max_train_windows: int | None = None  # use at most this many training windows (evenly spread)
    max_val_windows: int | None = None
    # Each epoch, also stream the validation sequences through the model and report ADD-S / ADD(-S)
    # AUC, cardinality error, false negatives and box AP (motpose_core.train.validation).
    val_pose_metrics: bool = True
    val_score_threshold: float = 0.5  # detections below this score do not count for the pose and set metrics


@dataclass
class OptimConfig:
    """AdamW, learning-rate schedule, clipping and stopping (DETR's recipe, paper's lr and epochs)."""

    lr: float = 1e-4
    lr_backbone: float = 1e-5  # DETR trains the backbone at a tenth of the lr
    # lr of the pose path (a deviation): the RoI reader (model.roi), the keypoint MLP and the pose heads,
    # which learn from the keypoint and pose losses alone; null = lr
    lr_pose: float | None = None
    weight_decay: float = 1e-4
    epochs: int = 150
    batch_size: int = 4  # windows per step and per process; frames per step = batch_size * window
    clip: float = 0.1  # max gradient norm; 0 disables clipping
    # AdamW's eps (PyTorch's and DETR's 1e-8). After clipping, the gradients of the pose heads (their
    # loss is tiny in metres) can fall below it, which then damps their updates far below the lr.
    eps: float = 1e-8
    schedule: str = "step"  # step | cosine | none
    lr_drop: int = 100  # step schedule: epoch at which lr is multiplied by gamma
    gamma: float = 0.1
    warmup_steps: int = 0  # linear lr warm-up over the first steps (0 = none, the paper's setting)
    patience: int = 20  # early stopping: epochs without improvement of `monitor`; 0 disables it
    monitor: str = "loss"  # validation metric early stopping and best.pt follow
    monitor_mode: str = "min"  # min | max
    steps_per_epoch: int | None = None  # cap on optimiser steps per epoch; null = one pass over the data
    # compute precision (motpose_core.precision): auto = bf16 on a CPU with bf16 units and on a CUDA
    # GPU that supports it (else fp16 there), fp32 elsewhere | fp32 | bf16 | fp16 (CUDA only)
    precision: str = "auto"


@dataclass
class LossConfig:
    """Loss weights (paper), matching costs (DETR) and loss details."""

    weights: LossWeights = field(default_factory=LossWeights)
    eos_coef: float = 0.1  # weight of the no-object class in the class NLL
    match_class: float = 1.0
    match_bbox: float = 5.0
    match_giou: float = 2.0
    model_points: int = 500  # points per object for PLoss / SLoss
    cr_min_edge: float = 0.1  # cross-ratio: skip edges shorter than this (normalised image units)
    # Supervise every frame of a window (frame k fused with its k earlier frames), not only the last.
    # Off in the paper's recipe; a convergence aid that gives T times the supervision per image encoded.
    all_frames: bool = False
    # Not in the paper: the rotation PLoss of the non-symmetric objects is taken to the nearest of the
    # true rotation's half turns about the model axes, so that a look which leaves a half turn open is
    # not regressed to the mean of the turns (criterion.half_turn_ploss; docs/TRAINING.md)
    rotation_half_turns: bool = False
    # Not in the paper; with model.roi_head: its rotation loss, "ploss" (PLoss to the nearest half turn,
    # ShapeMatch-loss for symmetric objects) or "frobenius" (the squared Frobenius distance to the
    # nearest half turn, every object alike; criterion.half_turn_frobenius; docs/TRAINING.md)
    roi_rotation: str = "ploss"


@dataclass
class TrainConfig:
    """Everything `motpose train` needs."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    device: str = "cpu"  # cpu | cuda | cuda:N (cuda without a GPU: a warning, then cpu)
    workers: int = 2  # DataLoader worker processes
    seed: int = 42
    out_dir: str = "runs/motpose"
    log_every: int = 50  # also write a JSON-lines record every this many steps; 0 = epoch records only
    # true: also keep every epoch's weights as step<N>.pt (N = the training step at the epoch's end; no
    # optimiser state), to judge one run at several steps
    keep_checkpoints: bool = False
    source: str = field(default="<memory>", compare=False, repr=False)

    @property
    def window(self) -> int:
        return self.model.window

    @property
    def image_size(self) -> tuple[int, int]:
        return self.model.image_size

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping (JSON / YAML ready); `train_config_from_dict(to_dict())` gives an equal config."""
        out: dict[str, Any] = {"model": self.model.to_dict()}
        for name in ("data", "optim", "loss"):
            out[name] = _plain(getattr(self, name))
        for f in dataclasses.fields(self):
            if f.name not in ("model", "data", "optim", "loss", "source"):
                out[f.name] = getattr(self, f.name)
        return out


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return list(obj)
    return obj


def load_train_config(path: str | Path) -> TrainConfig:
    """Read and validate a training YAML; errors name the file and the field."""
    data = read_config_yaml(path, ConfigError)
    return train_config_from_dict(data if data is not None else {}, str(path))


def train_config_from_dict(data: Any, source: str = "<dict>", stored: bool = False) -> TrainConfig:
    """Build and validate a TrainConfig from a mapping (a parsed YAML file). `stored`: the config a
    checkpoint holds, written by any version; renamed metric names are updated instead of refused."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    values = _renamed_fields(dict(data), stored)
    model_data = values.pop("model", {}) or {}
    try:
        model = ModelConfig.from_dict(model_data, source)
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc)) from exc
    cfg = build_dataclass(TrainConfig, values, source, "", skip={"model", "source"})
    cfg.model = model
    cfg.source = source
    _validate(cfg)
    return cfg


def stored_train_config(checkpoint: str | Path, extra: dict[str, Any]) -> TrainConfig:
    """The training config a `motpose train` checkpoint stores in its `extra` (validated, renamed fields
    updated); ConfigError naming the file for a checkpoint without one (an exported model)."""
    if "train_config" not in extra:
        raise ConfigError(f"{checkpoint}: holds no training config (an exported model?); give a "
                          "checkpoint written by motpose train")
    return train_config_from_dict(extra["train_config"], f"{checkpoint} (its training config)", stored=True)


def _renamed_fields(values: dict[str, Any], stored: bool = False) -> dict[str, Any]:
    """Configs stored in checkpoints before `optim.precision` name it `optim.amp` (off = fp32); with
    `stored`, an `optim.monitor` of RENAMED_METRICS gets its new name."""
    optim = values.get("optim")
    if stored and isinstance(optim, dict) and str(optim.get("monitor")) in RENAMED_METRICS:
        optim = values["optim"] = {**optim, "monitor": RENAMED_METRICS[optim["monitor"]]}
    if isinstance(optim, dict) and "amp" in optim and "precision" not in optim:
        optim = dict(optim)
        amp = optim.pop("amp")
        optim["precision"] = "fp32" if amp == "off" else amp
        values["optim"] = optim
    return values


def fail_field(source: str, name: str, problem: str) -> typing.NoReturn:
    raise ConfigError(f"{source}: {name}: {problem}")


def build_dataclass(cls: type, data: Any, source: str, prefix: str,
                    skip: frozenset[str] | set[str] = frozenset()):
    """Instantiate dataclass `cls` from `data`, checking keys and value types field by field."""
    where = prefix.rstrip(".") or "<top level>"
    if not isinstance(data, dict):
        fail_field(source, where, f"must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls) if f.name not in skip]
    for key in data:
        if key not in known:
            fail_field(source, f"{prefix}{key}", f"unknown field (known: {', '.join(known)})")
    kwargs = {name: _convert(hints[name], data[name], source, f"{prefix}{name}")
              for name in known if name in data}
    return cls(**kwargs)


def _convert(hint: Any, value: Any, source: str, name: str) -> Any:
    """Check `value` against a field's type hint; return it converted (int -> float, list -> tuple)."""
    if dataclasses.is_dataclass(hint):
        return build_dataclass(hint, value if value is not None else {}, source, f"{name}.")
    args = typing.get_args(hint)
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, source, name)
    if typing.get_origin(hint) is list:
        if not isinstance(value, list):
            fail_field(source, name, f"must be a list, got {value!r}")
        return [_convert(args[0], v, source, f"{name}[{i}]") for i, v in enumerate(value)]
    if typing.get_origin(hint) is tuple:
        if not isinstance(value, list | tuple) or len(value) != len(args):
            fail_field(source, name, f"must be a list of {len(args)} values, got {value!r}")
        return tuple(_convert(a, v, source, name) for a, v in zip(args, value, strict=True))
    if hint is bool:
        if not isinstance(value, bool):
            fail_field(source, name, f"must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail_field(source, name, f"must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            fail_field(source, name, f"must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            fail_field(source, name, f"must be a string, got {value!r}")
        return value
    raise TypeError(f"config field {name}: unsupported type {hint!r}")


def _validate(cfg: TrainConfig) -> None:
    """Range checks and cross-field agreement (data vs model window / image size)."""
    src, d, o, lo = cfg.source, cfg.data, cfg.optim, cfg.loss
    if d.window is not None and d.window != cfg.model.window:
        fail_field(src, "data.window", f"{d.window} differs from model.window {cfg.model.window} "
                                  "(set one of them)")
    if d.image_size is not None and tuple(d.image_size) != cfg.model.image_size:
        fail_field(src, "data.image_size", f"{list(d.image_size)} differs from model.image_size "
                                      f"{list(cfg.model.image_size)} (set one of them)")
    for name, value in (("data.stride", d.stride), ("data.val_stride", d.val_stride),
                        ("optim.epochs", o.epochs), ("optim.batch_size", o.batch_size),
                        ("optim.lr_drop", o.lr_drop), ("loss.model_points", lo.model_points)):
        if value < 1:
            fail_field(src, name, f"must be >= 1, got {value}")
    for name, value in (("data.max_train_windows", d.max_train_windows), ("data.max_val_windows",
                        d.max_val_windows), ("optim.steps_per_epoch", o.steps_per_epoch)):
        if value is not None and value < 1:
            fail_field(src, name, f"must be >= 1 or null, got {value}")
    if o.lr_pose is not None and not o.lr_pose > 0:
        fail_field(src, "optim.lr_pose", f"must be a positive number or null, got {o.lr_pose}")
    for name, value in (("optim.lr", o.lr), ("optim.gamma", o.gamma), ("optim.eps", o.eps)):
        if not value > 0:
            fail_field(src, name, f"must be a positive number, got {value}")
    for name, value in (("optim.lr_backbone", o.lr_backbone), ("optim.weight_decay", o.weight_decay),
                        ("optim.clip", o.clip), ("optim.warmup_steps", o.warmup_steps),
                        ("optim.patience", o.patience), ("workers", cfg.workers),
                        ("log_every", cfg.log_every), ("loss.cr_min_edge", lo.cr_min_edge),
                        ("loss.match_class", lo.match_class), ("loss.match_bbox", lo.match_bbox),
                        ("loss.match_giou", lo.match_giou)):
        if value < 0:
            fail_field(src, name, f"must be >= 0, got {value}")
    for key, value in dataclasses.asdict(lo.weights).items():
        if value < 0:
            fail_field(src, f"loss.weights.{key}", f"must be >= 0, got {value}")
    if lo.weights.enc_cls > 0 and not cfg.model.encoder_class_head:
        fail_field(src, "loss.weights.enc_cls", "needs model.encoder_class_head: true (the head it trains)")
    for key in ("enc_bbox", "enc_giou"):
        if getattr(lo.weights, key) > 0 and not cfg.model.query_selection:
            fail_field(src, f"loss.weights.{key}",
                       "needs model.query_selection: true (the proposals it trains)")
    dense = [key for key in ("dense_cls", "dense_coords") if getattr(lo.weights, key) > 0]
    if dense and not cfg.model.dense_target_stride:
        fail_field(src, f"loss.weights.{dense[0]}", "needs model.dense_stride > 0 or model.roi_map: dense "
                   "/ both (the dense head it trains)")
    if cfg.model.dense_target_stride and not dense:
        field_name = "model.roi_map" if cfg.model.geometry_head else "model.dense_stride"
        fail_field(src, field_name, "needs loss.weights.dense_cls or dense_coords > 0 (the losses "
                   "that train the dense head)")
    if (lo.weights.reader_kp > 0) != cfg.model.keypoint_reader_teacher:
        fail_field(src, "loss.weights.reader_kp", "must be > 0 exactly when model.keypoint_reader_teacher is "
                   f"true (it is the loss that trains the teacher-forced reader), got {lo.weights.reader_kp}")
    roi_terms = ("roi_bbox", "roi_giou", "roi_rot", "roi_half_turn")
    for key in roi_terms:
        if (getattr(lo.weights, key) > 0) != cfg.model.roi_head:
            fail_field(src, f"loss.weights.{key}", "must be > 0 exactly when model.roi_head is true (the "
                       f"RoI head's losses train it and only it), got {getattr(lo.weights, key)}")
    if (lo.weights.roi_trans > 0) != cfg.model.roi_translation:
        fail_field(src, "loss.weights.roi_trans", "must be > 0 exactly when model.roi_translation is true "
                   f"(the loss that trains the RoI head's translation reader), got {lo.weights.roi_trans}")
    if (lo.weights.roi_cls > 0) != cfg.model.roi_class:
        fail_field(src, "loss.weights.roi_cls", "must be > 0 exactly when model.roi_class is true "
                   f"(the loss that trains the RoI head's class reader), got {lo.weights.roi_cls}")
    if (lo.weights.roi_depth > 0) != cfg.model.roi_depth:
        fail_field(src, "loss.weights.roi_depth", "must be > 0 exactly when model.roi_depth is true "
                   f"(the loss that trains the RoI head's depth reader), got {lo.weights.roi_depth}")
    if lo.roi_rotation not in ROI_ROTATION_LOSSES:
        fail_field(src, "loss.roi_rotation", f"must be one of {', '.join(ROI_ROTATION_LOSSES)}, "
                   f"got {lo.roi_rotation!r}")
    if lo.roi_rotation != "ploss" and not cfg.model.roi_head:
        fail_field(src, "loss.roi_rotation", f"{lo.roi_rotation} needs model.roi_head: true (the head it "
                   "trains)")
    if cfg.model.half_turn_class and not lo.rotation_half_turns:
        fail_field(src, "model.half_turn_class", "needs loss.rotation_half_turns: true (the rotation the "
                   "half turns complete is trained up to a half turn)")
    if (lo.weights.half_turn > 0) != cfg.model.half_turn_class:
        fail_field(src, "loss.weights.half_turn", "must be > 0 exactly when model.half_turn_class is true "
                   f"(it is the loss that trains the half-turn logits), got {lo.weights.half_turn}")
    if cfg.model.query_selection and lo.weights.enc_cls <= 0:
        fail_field(src, "loss.weights.enc_cls", "must be > 0 with model.query_selection (it trains the "
              "scores that select the queries)")
    if not d.train_splits:
        fail_field(src, "data.train_splits", "must name at least one split folder")
    if not 0.0 <= d.val_holdout < 1.0:
        fail_field(src, "data.val_holdout", f"must be in [0, 1), got {d.val_holdout}")
    if not 0.0 <= d.val_score_threshold < 1.0:
        fail_field(src, "data.val_score_threshold", f"must be in [0, 1), got {d.val_score_threshold}")
    if not 0.0 <= d.min_visib <= 1.0:
        fail_field(src, "data.min_visib", f"must be in [0, 1], got {d.min_visib}")
    if not 0.0 < lo.eos_coef <= 1.0:
        fail_field(src, "loss.eos_coef", f"must be in (0, 1], got {lo.eos_coef}")
    if lo.match_class == 0 and lo.match_bbox == 0 and lo.match_giou == 0:
        fail_field(src, "loss.match_class", "the matching costs cannot all be zero")
    for name, value, allowed in (("optim.schedule", o.schedule, SCHEDULES),
                                 ("optim.precision", o.precision, PRECISIONS),
                                 ("optim.monitor_mode", o.monitor_mode, MONITOR_MODES)):
        if value not in allowed:
            fail_field(src, name, f"must be one of {', '.join(allowed)}, got {value!r}")
    if not (cfg.device == "cpu" or cfg.device == "cuda" or cfg.device.startswith("cuda:")):
        fail_field(src, "device", f"must be cpu, cuda or cuda:N, got {cfg.device!r}")
    if not d.root:
        fail_field(src, "data.root", "must name the dataset folder")
    if o.monitor in RENAMED_METRICS:
        fail_field(src, "optim.monitor", f"{o.monitor!r} is now called {RENAMED_METRICS[o.monitor]!r} "
              "(ADD(-S) AUC: ADD-S for symmetric objects, ADD for the rest; val_adds_auc is ADD-S AUC)")
