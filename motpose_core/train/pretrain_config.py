"""The configuration of `motpose pretrain`: a dataclass tree read from YAML and validated on load.

Sections `data` (where the generated or BOP sequences are), `model` (the trunk: it must be the one
the detector config will load, `config/pretrain_lite.yaml` matches `config/synpick_lite.yaml`),
`optim`, `loss` and top-level run settings. Unknown keys and bad values raise `ConfigError` naming
the file and the dotted field, as the training config does.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from motpose_core.model.backbone import ARCHITECTURES
from motpose_core.model.config import BACKBONE_STAGES
from motpose_core.precision import PRECISIONS
from motpose_core.train.config import ConfigError, build_dataclass, fail_field
from motpose_core.yamlfile import read_config_yaml

DENSE_STRIDE = 8  # the grid of `model.dense_trunk.DenseTrunk`


@dataclass
class PretrainData:
    """The sequences the trunk learns from and the ones its diagnostics run on."""

    root: str = "data/synpick_lite_faces"  # dataset folder holding the split folders
    train_splits: list[str] = field(default_factory=lambda: ["train_pick3", "train_move3", "train_pick_bad"])
    test_root: str | None = None  # dataset folder of the diagnostic splits; null = `root`
    test_splits: list[str] = field(default_factory=list)  # empty: no diagnostics during the run
    test_stride: int = 5  # every n-th frame of each test sequence
    max_test_frames: int = 120  # at most this many test frames (evenly spread)
    catalog: str | None = None  # object catalogue YAML; null = config/objects/ycbv.yaml
    min_visib: float = 0.3  # objects less visible than this are left out of the rotation diagnostics
    augment: bool = True  # photometric jitter (as the detector's training)


@dataclass
class PretrainModel:
    """The trunk; it must match the detector config that will load it."""

    backbone: str = "resnet18"
    backbone_norm: str = "group"  # a trunk trained from scratch needs trainable norms
    backbone_stages: int = 3
    image_size: tuple[int, int] = (320, 240)  # (W, H) the images are resized to
    # start the trunk from this trunk file (a `motpose pretrain` trunk.pt, e.g. models/trunk_lite.pt)
    # instead of from scratch; the dense head starts fresh
    init_trunk: str | None = None


@dataclass
class PretrainOptim:
    steps: int = 3000
    batch_size: int = 8  # images per step
    lr: float = 1.0e-3
    weight_decay: float = 1.0e-4
    warmup_steps: int = 100  # linear warm-up, then cosine decay to 1 % of lr at `steps`
    clip: float = 1.0  # gradient-norm clipping; 0 = off
    precision: str = "auto"  # auto | fp32 | bf16 | fp16 (motpose_core.precision)
    train_trunk: bool = True  # false: the trunk stays as model.init_trunk loads it; only the head learns


@dataclass
class PretrainLoss:
    dense_cls: float = 1.0  # per-cell class NLL
    dense_coords: float = 1.0  # per-cell object-coordinate L1


@dataclass
class PretrainConfig:
    data: PretrainData = field(default_factory=PretrainData)
    model: PretrainModel = field(default_factory=PretrainModel)
    optim: PretrainOptim = field(default_factory=PretrainOptim)
    loss: PretrainLoss = field(default_factory=PretrainLoss)
    out_dir: str = "runs/pretrain"
    device: str = "cpu"
    seed: int = 0
    workers: int = 1  # data-loading processes (the dense targets are read from depth and masks)
    eval_every: int = 500  # steps between diagnostics on the test splits (and at the end)
    checkpoint_every: int = 100  # steps between writes of last.pt and the trunk file
    keep_trunks: bool = False  # also keep the trunk of every evaluation as trunk_step<N>.pt (+ .json)
    source: str = "<defaults>"

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data.pop("source")
        data["model"]["image_size"] = list(self.model.image_size)
        return data


def load_pretrain_config(path: str | Path) -> PretrainConfig:
    """Read and validate a pretraining YAML; errors name the file and the field."""
    data = read_config_yaml(path, ConfigError)
    return pretrain_config_from_dict(data if data is not None else {}, str(path))


def pretrain_config_from_dict(data: Any, source: str = "<dict>") -> PretrainConfig:
    """Build and validate a PretrainConfig from a mapping (a parsed YAML file)."""
    cfg = build_dataclass(PretrainConfig, data, source, "", skip={"source"})
    cfg.source = source
    _validate(cfg)
    return cfg


def _validate(cfg: PretrainConfig) -> None:
    src, d, m, o = cfg.source, cfg.data, cfg.model, cfg.optim
    if not d.root:
        fail_field(src, "data.root", "must name the dataset folder")
    if not d.train_splits:
        fail_field(src, "data.train_splits", "must name at least one split folder")
    if m.backbone not in ARCHITECTURES:
        fail_field(src, "model.backbone", f"must be one of {', '.join(ARCHITECTURES)}, got {m.backbone!r}")
    if m.backbone_norm != "group":
        fail_field(src, "model.backbone_norm", f"must be group (frozen BatchNorm without ImageNet statistics "
              f"normalises nothing), got {m.backbone_norm!r}")
    if m.backbone_stages not in BACKBONE_STAGES:
        fail_field(src, "model.backbone_stages", f"must be 3 or 4, got {m.backbone_stages!r}")
    if m.init_trunk is not None and not (isinstance(m.init_trunk, str) and m.init_trunk):
        fail_field(src, "model.init_trunk", f"must be a trunk file path or null, got {m.init_trunk!r}")
    if not isinstance(o.train_trunk, bool):
        fail_field(src, "optim.train_trunk", f"must be true or false, got {o.train_trunk!r}")
    if not o.train_trunk and m.init_trunk is None:
        fail_field(src, "optim.train_trunk", "false needs model.init_trunk (a head fitted to a random "
                   "trunk that never learns is no use)")
    if min(m.image_size) < DENSE_STRIDE:
        fail_field(src, "model.image_size",
                   f"must be at least {DENSE_STRIDE} pixels each way, got {list(m.image_size)}")
    for name, value in (("optim.steps", o.steps), ("optim.batch_size", o.batch_size),
                        ("data.test_stride", d.test_stride), ("data.max_test_frames", d.max_test_frames),
                        ("eval_every", cfg.eval_every), ("checkpoint_every", cfg.checkpoint_every)):
        if value < 1:
            fail_field(src, name, f"must be a positive integer, got {value}")
    for name, value in (("optim.warmup_steps", o.warmup_steps), ("workers", cfg.workers)):
        if value < 0:
            fail_field(src, name, f"must be >= 0, got {value}")
    if o.lr <= 0.0:
        fail_field(src, "optim.lr", f"must be a positive number, got {o.lr}")
    for name, value in (("optim.weight_decay", o.weight_decay), ("optim.clip", o.clip),
                        ("loss.dense_cls", cfg.loss.dense_cls), ("loss.dense_coords", cfg.loss.dense_coords)):
        if value < 0.0:
            fail_field(src, name, f"must be >= 0, got {value}")
    if cfg.loss.dense_cls == 0.0 and cfg.loss.dense_coords == 0.0:
        fail_field(src, "loss.dense_cls", "the two loss weights cannot both be zero")
    if o.precision not in PRECISIONS:
        fail_field(src, "optim.precision", f"must be one of {', '.join(PRECISIONS)}, got {o.precision!r}")
    if not 0.0 <= d.min_visib <= 1.0:
        fail_field(src, "data.min_visib", f"must be in [0, 1], got {d.min_visib}")
    if not (cfg.device == "cpu" or cfg.device == "cuda" or cfg.device.startswith("cuda:")):
        fail_field(src, "device", f"must be cpu, cuda or cuda:N, got {cfg.device!r}")
