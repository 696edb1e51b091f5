"""Do a checkpoint's object embeddings know the keypoints? A probe of what the detector's features
hold, apart from how well its keypoint head is trained.

The checkpoint is frozen. Over the windows of a training folder it gives, for every query that
Hungarian matching pairs with a ground-truth object (as in training), the fused last-layer embedding
and predicted box; a fresh keypoint MLP of the head's own shape and parametrisation (offsets from
the predicted box with `keypoints_in_box`) is then fitted to the ground-truth IBB keypoints of
those objects alone (full batch, AdamW, the keypoint L1 of the criterion). Reported on the training
objects and on a test folder's, each against two references: all 32 points at the predicted box's
centre (collapsed) and the checkpoint's own keypoints:

- keypoint L1: the criterion's (normalised image units, summed over x and y, mean over the points);
- spread: median ratio of the keypoints' mean distance from their centroid to the ground truth's;
- rotation: median error modulo a box's half turns of PnP on the keypoints (`motpose_core.model.pnp`),
  objects where PnP fails counted at 90 deg.

A probe far below the collapsed L1 on the test objects, where the checkpoint's own head is not,
means the features know the orientation and the head has not learned to read it; a probe that
fits the training objects only means the embeddings tell the objects apart but do not carry an
orientation that generalises.

    .venv/bin/python tools/research/keypoint_probe.py runs/ab_faces_pretrained/step1200.pt \\
        --train data/ab_faces/train_pick3 --test data/ab_faces_test/test_pick3 --out probe.json
"""

from __future__ import annotations

import argparse
import copy
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from motpose_core.catalog import ObjectCatalog, load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.data.dataset import PAPER_MIN_VISIB, WindowDataset, denormalise_points
from motpose_core.data.reader import find_sequences, read_sequence
from motpose_core.eval.rotation import rotation_error_modulo_half_turns_deg
from motpose_core.geometry import keypoint_spread
from motpose_core.model import criterion
from motpose_core.model.heads import DetectionHeads
from motpose_core.model.matcher import HungarianMatcher
from motpose_core.model.motpose import MOTPose
from motpose_core.model.pnp import solve_pnp

PNP_FAILED_DEG = 90.0


@torch.no_grad()
def collect(model: MOTPose, windows: Sequence[tuple[torch.Tensor, list[dict]]],
            catalog: ObjectCatalog) -> dict[str, torch.Tensor]:
    """The matched objects of the windows ((T, 3, H, W) images, T target dicts; the last frame is
    matched): emb (M, d), boxes (M, 4) predicted, reference (M, 4) (query selection's, else absent),
    keypoints (M, 32, 2) the checkpoint's, keypoints_gt, K (M, 3, 3), R_gt (M, 3, 3), size (M, 3) m."""
    matcher, parts = HungarianMatcher(), []
    for i in tqdm(range(len(windows)), desc="embeddings", unit="window", leave=False):
        images, targets = windows[i]
        K = torch.stack([t["K"] for t in targets])[None]  # (1, T, 3, 3)
        out = model(images[None], K, aux=False)
        target = targets[-1]
        ((src, tgt),) = matcher(out, [target])
        sizes = [catalog[int(label) + 1].size_m for label in target["labels"][tgt]]  # class = obj_id - 1
        part = {"emb": out["embeddings"][0, src], "boxes": out["pred_boxes"][0, src],
                "keypoints": out["pred_keypoints"][0, src], "keypoints_gt": target["keypoints"][tgt],
                "K": target["K"].expand(len(tgt), 3, 3), "R_gt": target["R"][tgt],
                "size": torch.tensor(np.array(sizes), dtype=torch.float32).reshape(-1, 3)}
        if "frame_references" in out:
            part["reference"] = out["frame_references"][0, -1, src]
        parts.append(part)
    if sum(len(p["emb"]) for p in parts) == 0:
        raise SystemExit("keypoint_probe: no matched objects in these windows (no visible ground truth)")
    return {key: torch.cat([p[key] for p in parts]).float() for key in parts[0]}


def probe_keypoints(heads: DetectionHeads, objects: dict[str, torch.Tensor]) -> torch.Tensor:
    """(M, 32, 2) keypoints of `heads` from the cached embeddings and boxes of `objects`."""
    return heads.keypoints(objects["emb"], objects.get("reference"), objects["boxes"])


def keypoint_l1(keypoints: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(M, 32, 2) twice -> the criterion's keypoint L1, the mean over the objects."""
    return criterion.keypoint_l1(keypoints, target).mean()


def fit_probe(heads: DetectionHeads, objects: dict[str, torch.Tensor], steps: int, lr: float,
              seed: int = 0) -> DetectionHeads:
    """A copy of `heads` whose keypoint MLP is re-initialised and fitted to the keypoints of `objects`."""
    torch.manual_seed(seed)
    probe = copy.deepcopy(heads).float().train()
    for layer in probe.keypoint_embed.layers:
        layer.reset_parameters()
    # Only keypoint_embed is in the graph: the boxes (and references) are cached inputs.
    optimiser = torch.optim.AdamW(probe.keypoint_embed.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, max(1, steps))
    for _ in tqdm(range(steps), desc="probe", unit="step", leave=False):
        loss = keypoint_l1(probe_keypoints(probe, objects), objects["keypoints_gt"])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    return probe.eval()


def pnp_rotation_errors(keypoints: np.ndarray, objects: dict[str, torch.Tensor],
                        image_size: tuple[int, int]) -> np.ndarray:
    """(M,) rotation error modulo half turns of PnP on normalised keypoints (M, 32, 2)."""
    return pnp_errors(denormalise_points(keypoints, image_size), objects["size"].numpy(),
                      objects["K"].numpy(), objects["R_gt"].numpy())


def pnp_errors(keypoints_px: np.ndarray, sizes: np.ndarray, K: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Keypoints (M, 32, 2) in pixels of objects of box extents sizes (M, 3) m seen through K (M, 3, 3)
    with true rotations R_gt (M, 3, 3) -> (M,) error modulo half turns of PnP on them, failures at
    PNP_FAILED_DEG."""
    errors = []
    for kp, size, camera, R in zip(keypoints_px, sizes, K, R_gt, strict=True):
        pose = solve_pnp(kp, size, camera)
        errors.append(PNP_FAILED_DEG if pose is None
                      else float(rotation_error_modulo_half_turns_deg(pose[0][None], R[None])[0]))
    return np.array(errors, dtype=np.float64).reshape(len(keypoints_px))


def summary(keypoints: torch.Tensor, objects: dict[str, torch.Tensor], image_size: tuple[int, int]) -> dict:
    """Keypoint L1, spread ratio and PnP rotation of keypoints (M, 32, 2) against the objects' truth."""
    kp, gt = keypoints.detach().double().numpy(), objects["keypoints_gt"].double().numpy()
    rotation = pnp_rotation_errors(kp, objects, image_size)
    return {"keypoint_l1": float(keypoint_l1(keypoints.detach(), objects["keypoints_gt"])),
            "spread_ratio": float(np.median(keypoint_spread(kp) / np.maximum(keypoint_spread(gt), 1e-9))),
            "rotation_deg_modulo_half_turns": float(np.median(rotation)),
            "rotation_under_30_deg": float(np.mean(rotation < 30.0))}


def evaluate(model: MOTPose, probe: DetectionHeads, objects: dict[str, torch.Tensor]) -> dict:
    """The probe's, the checkpoint's and the collapsed keypoints' summaries on `objects`."""
    with torch.no_grad():
        fitted = probe_keypoints(probe, objects)
    collapsed = objects["boxes"][:, None, :2].expand_as(objects["keypoints_gt"])
    size = model.cfg.image_size
    return {"objects": len(objects["emb"]), "probe": summary(fitted, objects, size),
            "checkpoint": summary(objects["keypoints"], objects, size),
            "collapsed": summary(collapsed, objects, size)}


def split_windows(folder: str, count: int, window: int, stride: int, image_size: tuple[int, int],
                  catalog: ObjectCatalog, tool: str = "keypoint_probe") -> WindowDataset:
    """Windows of `window` frames (every `stride`-th start) over the first `count` sequences of a
    split folder; `tool` names the script in the error for an empty folder."""
    paths = find_sequences(folder)[:count]
    if not paths:
        raise SystemExit(f"{tool}: no sequences under {folder}")
    return WindowDataset([read_sequence(p, catalog=catalog) for p in paths], window=window, stride=stride,
                         image_size=image_size, catalog=catalog, min_visib=PAPER_MIN_VISIB)


def folder_windows(model: MOTPose, folder: str, count: int, stride: int,
                   catalog: ObjectCatalog) -> WindowDataset:
    """The model's windows over the first `count` sequences of a split folder."""
    return split_windows(folder, count, model.cfg.window, stride, model.cfg.image_size, catalog)


def print_rows(rows: dict[str, dict], names: Sequence[str]) -> None:
    """One line per split and keypoint source (`names`) of `evaluate`-style rows."""
    width = max(len(name) for name in names)
    for split, row in rows.items():
        for name in names:
            r = row[name]
            print(f"{split:5s} {name:{width}s} keypoint L1 {r['keypoint_l1']:.3f}, "
                  f"spread x{r['spread_ratio']:.2f}, "
                  f"PnP rotation {r['rotation_deg_modulo_half_turns']:.0f} deg modulo half turns "
                  f"({100 * r['rotation_under_30_deg']:.0f} % under 30), {row['objects']} objects")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a checkpoint written by motpose train")
    parser.add_argument("--train", required=True, help="a split folder the probe is fitted on")
    parser.add_argument("--test", required=True, help="a split folder of unseen scenes")
    parser.add_argument("--sequences", type=int, default=48, help="the first N sequences of --train")
    parser.add_argument("--test-sequences", type=int, default=24, help="the first N sequences of --test")
    parser.add_argument("--stride", type=int, default=3, help="every N-th window start")
    parser.add_argument("--steps", type=int, default=3000, help="full-batch steps fitting the probe")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.steps < 1 or args.sequences < 1 or args.test_sequences < 1 or args.stride < 1:
        parser.error("--steps, --sequences, --test-sequences and --stride must be at least 1")
    torch.manual_seed(0)
    catalog = load_catalog()
    model, _, _ = load_checkpoint(args.checkpoint)
    model = model.float().eval()
    train_windows = folder_windows(model, args.train, args.sequences, args.stride, catalog)
    test_windows = folder_windows(model, args.test, args.test_sequences, args.stride, catalog)
    train, test = collect(model, train_windows, catalog), collect(model, test_windows, catalog)
    probe = fit_probe(model.heads, train, args.steps, args.lr)
    rows = {"train": evaluate(model, probe, train), "test": evaluate(model, probe, test)}
    print_rows(rows, ("collapsed", "checkpoint", "probe"))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"checkpoint": args.checkpoint, "train": args.train, "test": args.test,
                                        "steps": args.steps, "lr": args.lr, **rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
