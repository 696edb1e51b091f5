"""Does a trunk's feature map hold each object's keypoints inside its true box? A probe of what a
`motpose pretrain` trunk gives the detector's RoI features (`model.roi`) to read, apart from how
well any detector has been trained on it.

The trunk (a trunk.pt of `motpose pretrain`, or `random`: the weights a detector trained from
scratch starts with) is frozen. For every visible object of the frames of a training folder, its
stride-8 map (layer2, what `model.roi` samples) and, with `--maps both`, its last stage's map are
sampled on `model.roi`'s S x S grid inside the object's true box. A fresh probe of RoIFeatures'
shape (a 1x1 reduction per map, then an MLP) is fitted to the objects' IBB keypoints as offsets in
their boxes (minibatch AdamW, the criterion's keypoint L1) and judged on the training objects and
on a test folder's by `keypoint_probe.py`'s columns (keypoint L1, spread, PnP rotation modulo half
turns), against the collapsed guess (every point at the box centre).

A probe far below the collapsed guess on the test objects means the trunk's map carries the
orientation where a detector's RoI features can read it; one that fits the training objects only
means the map tells the scenes apart but holds no orientation that generalises.

    .venv/bin/python tools/research/trunk_probe.py runs/pretrain_lite/trunk.pt \\
        --train data/synpick_lite_faces/train_pick3 --test data/ab_faces_test/test_pick3 --out probe.json
    .venv/bin/python tools/research/trunk_probe.py random --train ... --test ...   # the reference
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from motpose_core.catalog import ObjectCatalog, load_catalog
from motpose_core.model.backbone import ResNet, load_torchvision_weights, zero_init_residuals
from motpose_core.model.heads import MLP, NUM_KEYPOINTS
from motpose_core.model.preprocess import normalize_images
from motpose_core.model.roi import GRID, REDUCED_CHANNELS, box_grid

sys.path.insert(0, str(Path(__file__).resolve().parent))
import keypoint_probe  # its summary columns, windows and printout, shared

MAPS = ("fine", "both")  # layer2 alone (as model.roi), or layer2 and the last stage


def load_trunk(spec: str, backbone: str, stages: int) -> ResNet:
    """A frozen GroupNorm trunk: the torchvision-named state dict file `spec`, or `random` (the
    from-scratch detector's start: residual branches zeroed past the frozen layer1)."""
    body = ResNet(backbone, "group", stages)
    if spec == "random":
        zero_init_residuals(body, skip_layer1=True)
    else:
        load_torchvision_weights(body, spec)
    return body.float().eval().requires_grad_(False)


def sample_boxes(feature_map: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """(1, C, h, w) map, (N, 4) cxcywh boxes -> (N, C, S, S): the map on `model.roi`'s grid per box."""
    n = len(boxes)
    grid = box_grid(boxes.float()).reshape(1, n * GRID, GRID, 2)  # (1, N*S, S, 2)
    patches = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros",
                            align_corners=False)  # (1, C, N*S, S)
    return patches[0].unflatten(1, (n, GRID)).permute(1, 0, 2, 3)  # (N, C, S, S)


@torch.no_grad()
def collect(body: nn.Module, frames: Sequence[tuple[torch.Tensor, list[dict]]],
            catalog: ObjectCatalog) -> dict[str, torch.Tensor]:
    """The visible objects of single-frame items ((1, 3, H, W) images, [target dict]): fine (M, C2, S,
    S) and last (M, C, S, S) patches at the true boxes, boxes (M, 4), keypoints_gt (M, 32, 2), K (M, 3,
    3), R_gt (M, 3, 3), size (M, 3) m."""
    parts = []
    for i in tqdm(range(len(frames)), desc="features", unit="frame", leave=False):
        images, targets = frames[i]
        target = targets[-1]
        if len(target["labels"]) == 0:
            continue
        last, fine = body.forward_with_stride8(normalize_images(images[-1:]))  # (1, C, ...), (1, C2, ...)
        sizes = [catalog[int(label) + 1].size_m for label in target["labels"]]  # class = obj_id - 1
        parts.append({"fine": sample_boxes(fine.contiguous(), target["boxes"]),
                      "last": sample_boxes(last.contiguous(), target["boxes"]),
                      "boxes": target["boxes"], "keypoints_gt": target["keypoints"],
                      "K": target["K"].expand(len(sizes), 3, 3), "R_gt": target["R"],
                      "size": torch.tensor(np.array(sizes), dtype=torch.float32).reshape(-1, 3)})
    if not parts:
        raise SystemExit("trunk_probe: no visible objects in these frames")
    return {key: torch.cat([p[key] for p in parts]).float() for key in parts[0]}


class RoIProbe(nn.Module):
    """Patches at the true boxes -> (M, 32, 2) keypoints, offsets from the box centre in box units."""

    def __init__(self, fine_channels: int, last_channels: int | None, hidden: int = 256) -> None:
        super().__init__()
        self.reduce_fine = nn.Conv2d(fine_channels, REDUCED_CHANNELS, 1)
        self.reduce_last = None if last_channels is None else nn.Conv2d(last_channels, REDUCED_CHANNELS, 1)
        maps = 1 if last_channels is None else 2
        self.mlp = MLP(maps * REDUCED_CHANNELS * GRID * GRID, hidden, NUM_KEYPOINTS * 2, 3)

    def forward(self, objects: dict[str, torch.Tensor]) -> torch.Tensor:
        features = [self.reduce_fine(objects["fine"]).flatten(1)]  # (M, R*S*S)
        if self.reduce_last is not None:
            features.append(self.reduce_last(objects["last"]).flatten(1))
        offsets = self.mlp(torch.cat(features, dim=1)).unflatten(-1, (NUM_KEYPOINTS, 2))  # (M, 32, 2)
        boxes = objects["boxes"]
        return boxes[:, None, :2] + boxes[:, None, 2:] * offsets


def _rows(objects: dict[str, torch.Tensor], index: torch.Tensor) -> dict[str, torch.Tensor]:
    return {key: value[index] for key, value in objects.items()}


def fit_probe(objects: dict[str, torch.Tensor], maps: str, steps: int, lr: float, batch: int = 256,
              seed: int = 0) -> RoIProbe:
    """A fresh RoIProbe fitted to the keypoints of `objects` (minibatches of `batch` objects)."""
    if maps not in MAPS:
        raise ValueError(f"maps must be one of {', '.join(MAPS)}, got {maps!r}")
    torch.manual_seed(seed)
    probe = RoIProbe(objects["fine"].shape[1], objects["last"].shape[1] if maps == "both" else None)
    optimiser = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, max(1, steps))
    count = len(objects["boxes"])
    for _ in tqdm(range(steps), desc="probe", unit="step", leave=False):
        rows = _rows(objects, torch.randint(count, (min(batch, count),)))
        loss = keypoint_probe.keypoint_l1(probe(rows), rows["keypoints_gt"])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    return probe.eval()


def evaluate(probe: RoIProbe, objects: dict[str, torch.Tensor], image_size: tuple[int, int]) -> dict:
    """The probe's and the collapsed keypoints' summaries (`keypoint_probe.summary`) on `objects`."""
    with torch.no_grad():
        fitted = probe(objects)
    collapsed = objects["boxes"][:, None, :2].expand_as(objects["keypoints_gt"])
    return {"objects": len(objects["boxes"]), "probe": keypoint_probe.summary(fitted, objects, image_size),
            "collapsed": keypoint_probe.summary(collapsed, objects, image_size)}


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.partition("x")
    try:
        return int(w), int(h)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from exc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trunk", help="a trunk.pt of motpose pretrain, or 'random'")
    parser.add_argument("--train", required=True, help="a split folder the probe is fitted on")
    parser.add_argument("--test", required=True, help="a split folder of unseen scenes")
    parser.add_argument("--sequences", type=int, default=256, help="the first N sequences of --train")
    parser.add_argument("--test-sequences", type=int, default=5, help="the first N sequences of --test")
    parser.add_argument("--stride", type=int, default=1, help="every N-th frame of --train")
    parser.add_argument("--test-stride", type=int, default=3, help="every N-th frame of --test")
    parser.add_argument("--maps", choices=MAPS, default="fine", help="fine: layer2 alone, as model.roi")
    parser.add_argument("--steps", type=int, default=3000, help="minibatch steps fitting the probe")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--backbone", default="resnet18")
    parser.add_argument("--stages", type=int, default=3)
    parser.add_argument("--image-size", type=_size, default=(320, 240), help="WIDTHxHEIGHT")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if min(args.steps, args.sequences, args.test_sequences, args.stride, args.test_stride) < 1:
        parser.error("--steps, --sequences, --test-sequences, --stride and --test-stride must be at least 1")
    catalog = load_catalog()
    body = load_trunk(args.trunk, args.backbone, args.stages)
    windows = lambda folder, count, stride: keypoint_probe.split_windows(  # noqa: E731
        folder, count, 1, stride, args.image_size, catalog, "trunk_probe")
    train = collect(body, windows(args.train, args.sequences, args.stride), catalog)
    test = collect(body, windows(args.test, args.test_sequences, args.test_stride), catalog)
    probe = fit_probe(train, args.maps, args.steps, args.lr)
    rows = {"train": evaluate(probe, train, args.image_size), "test": evaluate(probe, test, args.image_size)}
    keypoint_probe.print_rows(rows, ("collapsed", "probe"))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"trunk": args.trunk, "train": args.train, "test": args.test,
                                        "maps": args.maps, "steps": args.steps, "lr": args.lr, **rows},
                                       indent=2) + "\n")


if __name__ == "__main__":
    main()
