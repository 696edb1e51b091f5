"""Can the RoI patch read an object's depth better than a constant? A probe of what a depth read in the
RoI head (`model.roi_head`) would give, apart from any detector training.

The detector (a checkpoint with the RoI head) is frozen. Its RoI map of every frame of the training
folders is collected once (`motpose fit-roi-head`'s `collect_maps`), and a fresh reader of the head's
(`roi_head.PatchReader`: 1 x 1 reduction, three 3 x 3 convolutions, MLP) is fitted to each object's
depth at its true box displaced as a detector's (`--box-noise`) and refined by the checkpoint's own box
reader: the read is the log of the depth's ratio to the pose head's prior (`model.depth_prior` scaled
by f / f_train, as `heads.decode_pose`; `roi_head.read_depth`), the loss its L1 (a relative error, every
object alike).
`--box-size` also gives the MLP the logs of the box's sides in image units: the patch is resampled to
a fixed grid, so without them the reader sees no scale. `model.roi_depth` is this reader with
`--box-size`, inside the head. Judged on held-out folders by the median depth
error in centimetres against a constant (the training objects' median depth).

    .venv/bin/python tools/research/depth_probe.py runs/x/best_roi.pt --train data/ab_faces/train_pick3 \\
        --test data/ab_faces_test/test_pick3 --stride 2 --box-size --out depth_probe.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.data.dataset import PAPER_MIN_VISIB
from motpose_core.model.roi import displaced_boxes
from motpose_core.model.roi_head import DEPTH, PatchReader, read_depth
from motpose_core.train.roi_stage import FrameMaps, collect_maps, split_dataset


def frame_read(model, reader: PatchReader, frames: FrameMaps, i: int, noise: float,
               generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """The reader's depth (G,) at frame i's true boxes displaced by `noise` and refined by the
    checkpoint's box reader, and the true depths (G,)."""
    target = frames.targets[i]
    maps = frames.maps[i:i + 1].float()
    shown = displaced_boxes(target["boxes"].float(), noise, generator)
    with torch.no_grad():
        refined = model.boxed_roi(maps, [shown], 0.0)["boxes"]
    log_ratio = reader(maps, refined[None])[0, :, 0]  # (G,)
    z = read_depth(log_ratio, target["K"].float(), model.cfg.depth_prior, model.cfg.f_train)
    return z, target["t"][:, 2].float()


def fit(model, reader: PatchReader, frames: FrameMaps, steps: int, batch: int, noise: float,
        lr: float, seed: int) -> list[float]:
    """AdamW with cosine decay on the L1 of the log depth; the mean loss of every 100 steps."""
    optimizer = torch.optim.AdamW(reader.parameters(), lr=lr, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(seed)
    log, window = [], []
    for step in tqdm(range(steps), desc="depth probe", unit="step"):
        for group in optimizer.param_groups:
            group["lr"] = lr * 0.5 * (1.0 + math.cos(math.pi * step / steps))
        pick = torch.randint(len(frames.targets), (batch,), generator=generator).tolist()
        pairs = [frame_read(model, reader, frames, i, noise, generator) for i in pick]
        z = torch.cat([p[0] for p in pairs])
        z_gt = torch.cat([p[1] for p in pairs])
        loss = (z.log() - z_gt.log()).abs().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        window.append(float(loss.detach()))
        if len(window) == 100:
            log.append(float(np.mean(window)))
            window = []
    return log


@torch.no_grad()
def score(model, reader: PatchReader, frames: FrameMaps, noise: float, constant: float) -> dict[str, float]:
    """Median depth error (cm) of the reader and of `constant` at every true object of `frames`."""
    generator = torch.Generator().manual_seed(1)
    pairs = [frame_read(model, reader, frames, i, noise, generator) for i in range(len(frames.targets))]
    z = torch.cat([p[0] for p in pairs]).double().numpy()
    z_gt = torch.cat([p[1] for p in pairs]).double().numpy()
    return {"objects": len(z), "depth_cm": float(100 * np.median(np.abs(z - z_gt))),
            "constant_depth_cm": float(100 * np.median(np.abs(constant - z_gt)))}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a detector with the RoI head (its box reader refines the boxes)")
    parser.add_argument("--train", nargs="+", required=True, help="split folders the probe is fitted on")
    parser.add_argument("--test", nargs="+", required=True, help="split folders of unseen scenes")
    parser.add_argument("--stride", type=int, default=1, help="every N-th frame of --train")
    parser.add_argument("--steps", type=int, default=2400)
    parser.add_argument("--batch", type=int, default=8, help="frames per step")
    parser.add_argument("--box-noise", type=float, default=0.15)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--box-size", action="store_true", help="the MLP also reads the box's size")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    device = torch.device("cpu")
    model = load_checkpoint(args.checkpoint, device)[0].float().eval().requires_grad_(False)
    if model.roi_head is None:
        parser.error(f"{args.checkpoint} has no RoI head (model.roi_head): fit one with motpose fit-roi-head")
    catalog = load_catalog()
    train = collect_maps(model, split_dataset(args.train, model, catalog, args.stride, PAPER_MIN_VISIB),
                         device)
    tests = {f: collect_maps(model, split_dataset([f], model, catalog, 1, PAPER_MIN_VISIB), device)
             for f in args.test}
    constant = float(np.median(torch.cat([t["t"][:, 2] for t in train.targets]).numpy()))
    torch.manual_seed(args.seed)
    reader = PatchReader(model.roi_head.box_reader.reduce.in_channels, DEPTH, args.box_size)
    losses = fit(model, reader, train, args.steps, args.batch, args.box_noise, args.lr, args.seed)
    rows = {name: score(model, reader, frames, args.box_noise, constant) for name, frames in tests.items()}
    for folder, row in rows.items():
        print(f"{folder}: depth {row['depth_cm']:.2f} cm off (a constant {constant:.3f} m: "
              f"{row['constant_depth_cm']:.2f} cm), {row['objects']} objects")
    if args.out:
        settings = {**vars(args), "out": str(args.out)}
        args.out.write_text(json.dumps({"checkpoint": args.checkpoint, "settings": settings, "losses": losses,
                                        "test": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
