"""Can the rotation be learned from what an object looks like? A probe outside the MOTPose model.

A small CNN reads a square crop about the ground-truth box of every object (its longer side enlarged
1.25x, resampled to 48x48) and its class, and is trained from scratch with the model's own rotation
loss (PLoss, ShapeMatch-Loss for symmetric classes, `SetCriterion.pose_losses`) to give the 6-D
rotation. Three runs: plain; with every training crop turned by a random angle about the optical
axis and its rotation turned with it (the in-plane augmentation of pose estimators: more distinct
rotations from the same images); and with blank crops (the class alone), the baseline that cannot
see the object's orientation. Printed and saved: the median rotation
error (also modulo a box's half turns, as `tools/research/query_errors.py`), the spread of the predicted
rotations and the mean rotation loss, on the training crops and on unseen test crops.

    .venv/bin/python tools/research/rotation_probe.py --train data/synpick_lite_marked_x4/train_pick3 \\
        --test data/synpick_lite_marked/test_pick3 --out out/rotation_probe_one_split.json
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
CONTEXT = 1.25  # the crop is the square around the box's longer side enlarged by this factor
RUNS = {"plain": ("crop + class", False, False),  # name: (what the probe reads, blank crops, turned crops)
        "turned": ("crop + class, crops turned about the optical axis", False, True),
        "blank": ("class only (blank crops)", True, False)}
WIDE = 68  # stored crops are sqrt(2) wider (about CROP * sqrt(2)), so every turned crop fits inside


def _steps(n: int) -> torch.Tensor:
    return (torch.arange(n, dtype=torch.float32) + 0.5) / n - 0.5  # (n,) in (-0.5, 0.5)


def wide_crops(image: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Image (3, H, W) in [0, 1], boxes (M, 4) cxcywh normalised -> (M, 3, WIDE, WIDE): squares in
    pixels about the boxes' centres, sqrt(2) x CONTEXT x the longer box side wide."""
    h, w = image.shape[-2:]
    ys, xs = torch.meshgrid(_steps(WIDE), _steps(WIDE), indexing="ij")
    side = torch.maximum(boxes[:, 2] * w, boxes[:, 3] * h) * CONTEXT * 2.0 ** 0.5  # (M,) pixels
    gx = boxes[:, None, None, 0] + xs * side[:, None, None] / w  # (M, S, S) normalised image x
    gy = boxes[:, None, None, 1] + ys * side[:, None, None] / h
    grid = 2.0 * torch.stack([gx, gy], dim=-1) - 1.0  # (M, S, S, 2)
    return F.grid_sample(image.expand(len(boxes), -1, -1, -1), grid, align_corners=False)


def turned_crops(wide: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Wide crops (M, 3, WIDE, WIDE) -> their central CROP x CROP squares (M, 3, CROP, CROP), the image
    content turned by `angle` (M,) radians about the crop centre (x right, y down: the view of a
    camera turned by -angle about its optical axis, so the object's rotation becomes Rz(angle) R)."""
    ys, xs = torch.meshgrid(_steps(CROP), _steps(CROP), indexing="ij")
    out = torch.stack([xs, ys], dim=-1) / 2.0 ** 0.5  # (S, S, 2) offsets in wide-crop units
    c, s = torch.cos(angle)[:, None, None], torch.sin(angle)[:, None, None]  # (M, 1, 1)
    src_x = c * out[..., 0] + s * out[..., 1]  # the source of each output pixel: turned back by -angle
    src_y = -s * out[..., 0] + c * out[..., 1]
    return F.grid_sample(wide, 2.0 * torch.stack([src_x, src_y], dim=-1), align_corners=False)


def about_z(angle: torch.Tensor) -> torch.Tensor:
    """(M,) radians -> (M, 3, 3) rotations about the camera's optical axis."""
    c, s, zero, one = torch.cos(angle), torch.sin(angle), torch.zeros_like(angle), torch.ones_like(angle)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).unflatten(-1, (3, 3))


def collect(splits: list[str], sequences: int, stride: int, catalog) -> dict[str, torch.Tensor]:
    """Every object of every `stride`-th frame of the first `sequences` of each split (visibility >= 30 %)."""
    seqs = [read_sequence(p, catalog=catalog) for split in splits for p in find_sequences(split)[:sequences]]
    data = WindowDataset(seqs, window=1, stride=stride, image_size=(320, 240), catalog=catalog, min_visib=0.3)
    parts: dict[str, list[torch.Tensor]] = {"wide": [], "labels": [], "R": []}
    for i in range(len(data)):
        images, targets = data[i]
        target = targets[-1]
        if len(target["labels"]) == 0:
            continue
        parts["wide"].append(wide_crops(images[-1], target["boxes"]))
        parts["labels"].append(target["labels"])
        parts["R"].append(target["R"].float())
    out = {key: torch.cat(value) for key, value in parts.items()}
    out["crops"] = turned_crops(out["wide"], torch.zeros(len(out["labels"])))
    return out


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
                batch: int, lr: float, blank: bool, turn: bool, seed: int) -> Probe:
    """`turn`: every training crop turned by a random angle about the optical axis, its rotation with it."""
    torch.manual_seed(seed)
    probe = Probe(num_classes)
    optimizer = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    for _ in range(steps):
        pick = torch.randint(len(train["labels"]), (batch,))
        x, R_gt, labels = train["crops"][pick], train["R"][pick], train["labels"][pick]
        if turn:
            angle = (torch.rand(batch) * 2.0 - 1.0) * torch.pi
            x, R_gt = turned_crops(train["wide"][pick], angle), about_z(angle) @ R_gt
        x = torch.zeros_like(x) if blank else x
        loss = rotation_loss(criterion, probe(x, labels), labels, R_gt)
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
    parser.add_argument("--train", nargs="+", required=True, help="training split folders")
    parser.add_argument("--test", nargs="+", required=True, help="test split folders")
    parser.add_argument("--train-sequences", type=int, default=96, help="the first N of each training split")
    parser.add_argument("--test-sequences", type=int, default=5, help="the first N of each test split")
    parser.add_argument("--stride", type=int, default=2, help="every N-th training frame")
    parser.add_argument("--test-stride", type=int, default=2, help="every N-th test frame")
    parser.add_argument("--runs", nargs="+", choices=list(RUNS), default=list(RUNS))
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    catalog = load_catalog()
    criterion = SetCriterion.from_catalog(catalog, HungarianMatcher(), num_points=300)
    train = collect(args.train, args.train_sequences, args.stride, catalog)
    test = collect(args.test, args.test_sequences, args.test_stride, catalog)
    print(f"{len(train['labels'])} training crops, {len(test['labels'])} test crops")
    rows = []
    for run in args.runs:
        name, blank, turn = RUNS[run]
        start = time.perf_counter()
        probe = train_probe(train, criterion, catalog.num_classes, args.steps, args.batch, args.lr, blank,
                            turn, args.seed)
        row = {"input": name,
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
