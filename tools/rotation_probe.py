"""Can the rotation be learned from what an object looks like? A probe outside the MOTPose model.

A small CNN reads the ground-truth box of every object (enlarged 1.25x, resampled to 48x48, as
`motpose_core.model.roi` samples its boxes) and its class, and is trained from scratch with the
model's own rotation loss (PLoss, ShapeMatch-Loss for symmetric classes, `SetCriterion.pose_losses`)
to give the 6-D rotation. The same probe with blank crops (the class alone) is the baseline: the
best a model does that cannot see the object's orientation. Printed and saved: the median rotation
error (also modulo a box's half turns, as `tools/query_errors.py`), the spread of the predicted
rotations and the mean rotation loss, on the training crops and on unseen test crops.

    .venv/bin/python tools/rotation_probe.py --train data/synpick_lite_marked_x4/train_pick3 \\
        --test data/synpick_lite_marked/test_pick3 --out results/rotation_probe.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from motpose_core.catalog import load_catalog
from motpose_core.data.dataset import WindowDataset
from motpose_core.data.reader import find_sequences, read_sequence
from motpose_core.eval.rotation import (
    rotation_error_deg,
    rotation_error_modulo_half_turns_deg,
    rotation_spread_deg,
)
from motpose_core.model import geometry
from motpose_core.model.criterion import SetCriterion
from motpose_core.model.matcher import HungarianMatcher

CROP = 48  # pixels per crop side
CONTEXT = 1.25  # the crop is the box enlarged by this factor about its centre


def crops(images: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Image (3, H, W) in [0, 1], boxes (M, 4) cxcywh normalised -> (M, 3, CROP, CROP) bilinear crops."""
    steps = (torch.arange(CROP, dtype=torch.float32) + 0.5) / CROP - 0.5  # (S,)
    ys, xs = torch.meshgrid(steps, steps, indexing="ij")
    offsets = torch.stack([xs, ys], dim=-1)  # (S, S, 2)
    centre, size = boxes[:, None, None, :2], boxes[:, None, None, 2:] * CONTEXT  # (M, 1, 1, 2)
    grid = 2.0 * (centre + offsets * size) - 1.0  # (M, S, S, 2)
    return F.grid_sample(images.expand(len(boxes), -1, -1, -1), grid, align_corners=False)


def collect(split: str, sequences: int, stride: int, catalog) -> dict[str, torch.Tensor]:
    """Every object of every `stride`-th frame of the first `sequences` of a split (visibility >= 30 %)."""
    seqs = [read_sequence(p, catalog=catalog) for p in find_sequences(split)[:sequences]]
    data = WindowDataset(seqs, window=1, stride=stride, image_size=(320, 240), catalog=catalog, min_visib=0.3)
    parts: dict[str, list[torch.Tensor]] = {"crops": [], "labels": [], "R": []}
    for i in range(len(data)):
        images, targets = data[i]
        target = targets[-1]
        if len(target["labels"]) == 0:
            continue
        parts["crops"].append(crops(images[-1], target["boxes"]))
        parts["labels"].append(target["labels"])
        parts["R"].append(target["R"].float())
    return {key: torch.cat(value) for key, value in parts.items()}


class Probe(nn.Module):
    """Crop (M, 3, 48, 48) + class (M,) -> 6-D rotation (M, 6), identity at the start."""

    def __init__(self, num_classes: int, width: int = 64) -> None:
        super().__init__()
        layers, cin = [], 3
        for cout in (width // 2, width, 2 * width, 2 * width):  # 48 -> 24 -> 12 -> 6 -> 3
            layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(8, cout), nn.ReLU()]
            cin = cout
        self.features = nn.Sequential(*layers, nn.Flatten())  # (M, 2w * 9)
        self.classes = nn.Embedding(num_classes, 2 * width)
        self.head = nn.Sequential(nn.Linear(2 * width * 9 + 2 * width, 256), nn.ReLU(), nn.Linear(256, 6))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)
        self.register_buffer("identity", torch.tensor(geometry.IDENTITY_6D), persistent=False)

    def forward(self, crop: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.features(crop), self.classes(labels)], dim=-1)) + self.identity


def rotation_loss(criterion: SetCriterion, rot6d: torch.Tensor, labels: torch.Tensor,
                  R_gt: torch.Tensor) -> torch.Tensor:
    """The model's mean rotation loss (PLoss / ShapeMatch-Loss by class) of 6-D rotations (M, 6)."""
    R = geometry.rot6d_to_matrix(rot6d)
    t = torch.zeros(len(labels), 3)
    return criterion.pose_losses(R, t, labels, R_gt, t, float(len(labels)))["loss_rot"]


@torch.no_grad()
def scores(probe: Probe, criterion: SetCriterion, data: dict[str, torch.Tensor],
           blank: bool) -> dict[str, float]:
    probe.eval()
    x = torch.zeros_like(data["crops"]) if blank else data["crops"]
    rot6d = torch.cat([probe(x[i:i + 256], data["labels"][i:i + 256]) for i in range(0, len(x), 256)])
    R = geometry.rot6d_to_matrix(rot6d).double().numpy()
    R_gt = data["R"].double().numpy()
    modulo = rotation_error_modulo_half_turns_deg(R, R_gt)
    probe.train()
    return {"rotation_loss": float(rotation_loss(criterion, rot6d, data["labels"], data["R"])),
            "rotation_deg": float(np.median(rotation_error_deg(R, R_gt))),
            "rotation_deg_modulo_half_turns": float(np.median(modulo)),
            "rotation_spread_deg": rotation_spread_deg(R),
            "rotation_spread_gt_deg": rotation_spread_deg(R_gt)}


def train_probe(train: dict[str, torch.Tensor], criterion: SetCriterion, num_classes: int, steps: int,
                batch: int, lr: float, blank: bool, seed: int) -> Probe:
    torch.manual_seed(seed)
    probe = Probe(num_classes)
    optimizer = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    for _ in range(steps):
        pick = torch.randint(len(train["labels"]), (batch,))
        x = train["crops"][pick]
        x = torch.zeros_like(x) if blank else x
        labels = train["labels"][pick]
        loss = rotation_loss(criterion, probe(x, labels), labels, train["R"][pick])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    return probe


def summary(part: str, r: dict[str, float]) -> str:
    return (f"{part} rotation {r['rotation_deg']:.0f} deg ({r['rotation_deg_modulo_half_turns']:.0f} modulo "
            f"half turns), spread {r['rotation_spread_deg']:.0f} "
            f"(ground truth {r['rotation_spread_gt_deg']:.0f}), loss {r['rotation_loss']:.5f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", required=True, help="a training split folder")
    parser.add_argument("--test", required=True, help="a test split folder")
    parser.add_argument("--train-sequences", type=int, default=96)
    parser.add_argument("--test-sequences", type=int, default=5)
    parser.add_argument("--stride", type=int, default=2, help="every N-th frame")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    catalog = load_catalog()
    criterion = SetCriterion.from_catalog(catalog, HungarianMatcher(), num_points=300)
    train = collect(args.train, args.train_sequences, args.stride, catalog)
    test = collect(args.test, args.test_sequences, args.stride, catalog)
    print(f"{len(train['labels'])} training crops, {len(test['labels'])} test crops")
    rows = []
    for blank in (False, True):
        start = time.perf_counter()
        probe = train_probe(train, criterion, catalog.num_classes, args.steps, args.batch, args.lr, blank,
                            args.seed)
        row = {"input": "class only (blank crops)" if blank else "crop + class",
               "train_s": time.perf_counter() - start,
               "train": scores(probe, criterion, train, blank), "test": scores(probe, criterion, test, blank)}
        rows.append(row)
        print(f"{row['input']}: {row['train_s']:.0f} s; "
              + "; ".join(summary(part, row[part]) for part in ("train", "test")))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "out"}
        args.out.write_text(json.dumps({"settings": {**settings, "crop": CROP, "context": CONTEXT,
                                                     "train_crops": len(train["labels"]),
                                                     "test_crops": len(test["labels"])},
                                        "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
