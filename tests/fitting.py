"""Toy windows with ground truth and a tiny MOTPose fitted to a few of them, for the tests.

`ToyWindows` draws catalogue objects as flat-coloured projected boxes (camera `K_TOY`, W x H
pixels). `fit_tiny_model` overfits a tiny model to four such frames (two windows of two); the
training test checks how close it gets, the node test runs the saved model in the ROS node on
the same frames. The fit is deterministic (the trainer seeds everything), so a session fixture
(`fitted_toy` in conftest.py) fits once for all tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from motpose_core import geometry
from motpose_core.catalog import load_catalog
from motpose_core.data.dataset import normalise_points
from motpose_core.model.motpose import MOTPose
from motpose_core.train.config import TrainConfig, train_config_from_dict
from motpose_core.train.engine import train

W, H, F = 96, 72, 90.0
K_TOY = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


class ToyWindows(Dataset):
    """Windows of T frames showing 1-2 catalogue objects drawn as flat-coloured projected boxes.

    Item i: images (T, 3, H, W) in [0, 1] and T target dicts (labels = catalogue id - 1, boxes,
    keypoints, R, t, K); the objects move 4 mm along x per frame.
    """

    def __init__(self, count: int, window: int, seed: int = 0, repeat: int = 1, max_objects: int = 2) -> None:
        catalog = load_catalog()
        self.repeat = repeat
        rng = np.random.default_rng(seed)
        self.items = []
        for _ in range(count):
            objs = [(int(rng.integers(1, catalog.num_classes + 1)), _rotation(rng),
                     np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.05, 0.05), rng.uniform(0.5, 0.7)]))
                    for _ in range(int(rng.integers(1, max_objects + 1)))]
            frames = []
            for step in range(window):
                image = np.full((H, W, 3), 40, np.uint8)
                target = {k: [] for k in ("labels", "boxes", "keypoints", "R", "t")}
                for obj_id, R, t in objs:
                    t = t + np.array([0.004 * step, 0.0, 0.0])
                    kp = geometry.project_model(geometry.ibb_keypoints(catalog[obj_id].size_m), R, t, K_TOY)
                    hull = cv2.convexHull(kp.astype(np.float32)).astype(np.int32)
                    color = [int(c) for c in catalog[obj_id].proxy_color]
                    cv2.fillConvexPoly(image, hull, color)
                    cv2.polylines(image, [kp[:8].astype(np.int32).reshape(-1, 1, 2)], False, (255, 255, 255))
                    norm = normalise_points(kp, (W, H))
                    lo, hi = norm.min(0).clip(0, 1), norm.max(0).clip(0, 1)
                    target["labels"].append(obj_id - 1)
                    target["boxes"].append(np.concatenate([(lo + hi) / 2, hi - lo]))
                    target["keypoints"].append(norm)
                    target["R"].append(R)
                    target["t"].append(t)
                frame = {k: torch.tensor(np.array(v), dtype=torch.int64 if k == "labels" else torch.float32)
                         for k, v in target.items()}
                frame["K"] = torch.tensor(K_TOY, dtype=torch.float32)
                frames.append((torch.from_numpy(image).permute(2, 0, 1).float() / 255.0, frame))
            self.items.append((torch.stack([f[0] for f in frames]), [f[1] for f in frames]))

    def __len__(self) -> int:
        return len(self.items) * self.repeat

    def __getitem__(self, i: int):
        return self.items[i % len(self.items)]

    def rgb_frames(self, i: int) -> list[np.ndarray]:
        """The frames of window i as (H, W, 3) uint8 RGB images, as a camera would send them."""
        images = self.items[i][0]  # (T, 3, H, W) in [0, 1]
        return list((images * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy())


def collate_toy(batch):
    return torch.stack([b[0] for b in batch]), [b[1] for b in batch]


def tiny_config(tmp_path: Path, **sections) -> dict:
    """A tiny training config dict (resnet18, d 32, 6 queries, T = 2, CPU), sections overridden."""
    cfg = {
        "model": {"backbone": "resnet18", "d_model": 32, "nheads": 4, "enc_layers": 1, "dec_layers": 1,
                  "dim_feedforward": 64, "dropout": 0.0, "num_queries": 6, "image_size": [W, H], "window": 2,
                  "f_train": F, "depth_prior": 0.6},
        "optim": {"lr": 1e-3, "lr_backbone": 0.0, "epochs": 2, "batch_size": 2, "schedule": "none",
                  "patience": 0, "precision": "fp32"},
        "loss": {"model_points": 100},
        "data": {"root": str(tmp_path / "none")},
        "device": "cpu", "workers": 0, "seed": 3, "out_dir": str(tmp_path / "run"), "log_every": 0,
    }
    for name, values in sections.items():
        if isinstance(values, dict):
            cfg[name] = {**cfg.get(name, {}), **values}
        else:
            cfg[name] = values
    return cfg


def rotation_error_deg(R_pred: np.ndarray | torch.Tensor, R_true: np.ndarray | torch.Tensor) -> float:
    """Angle of the rotation between two rotation matrices, in degrees."""
    rel = np.asarray(R_pred, dtype=np.float64).T @ np.asarray(R_true, dtype=np.float64)
    return math.degrees(math.acos(float(np.clip((np.trace(rel) - 1) / 2, -1.0, 1.0))))


@dataclass
class FittedToy:
    """A tiny model fitted to `data`, its training config and run folder (metrics.jsonl)."""

    model: MOTPose
    cfg: TrainConfig
    data: ToyWindows
    run_dir: Path


def fit_tiny_model(tmp_path: Path) -> FittedToy:
    """Overfit a tiny model to 4 toy frames (2 windows of 2, one object each): 3 epochs of 100 steps.

    Every frame of a window is supervised (`loss.all_frames`), so the single-frame output of a
    window's first frame is fitted as well as the fused output of its second.
    """
    data = ToyWindows(2, 2, seed=5, repeat=100, max_objects=1)  # 4 frames; an epoch = 100 steps
    cfg = train_config_from_dict(tiny_config(tmp_path, optim={"epochs": 3, "batch_size": 2, "lr": 2e-3,
                                                              "clip": 1.0},
                                             loss={"all_frames": True}, log_every=1))
    result = train(cfg, datasets=(data, None), collate_fn=collate_toy, progress=False)
    return FittedToy(result.model.eval(), cfg, data, Path(cfg.out_dir))
