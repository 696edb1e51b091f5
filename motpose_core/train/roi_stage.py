"""`motpose fit-roi-head`: fit the RoI pose head (`model.roi_head`) on a trained detector held fixed.

Trained inside the detector, the RoI head reads the rotation slowly: each detector step gives it
the few objects of a few supervised frames, at the price of the whole backbone, transformer and
matcher, and the map it reads changes under it. A reader of the same patches fitted on a frozen
trunk learns in minutes (tools/research/trunk_probe.py; docs/EXPERIMENTS.md, 2026-12-24). This
command is that read as a second training stage, as two-stage detectors train their RoI heads on a
fixed backbone:

1. the detector's RoI map (`MOTPose.roi_map`, layer2) of every frame of the given split folders is
   computed once with the detector frozen, and kept (float16, about 0.3 MB a frame at 320x240) with
   the frame's targets;
2. the RoI head alone is fitted on them: each step reads the true boxes of `--frames-per-step`
   random frames, each box displaced anew as a detector's (`--box-noise`), with the training
   criterion's RoI losses (`SetCriterion.roi_losses`: refined box L1 and GIoU, the rotation's
   distance to the nearest half turn of the truth (`--rotation-loss`), half-turn cross-entropy, and
   the L1 of the reader of the projected centre, `model.roi_translation`, which `--translation`, the
   default, adds, the L1 of the log depth of the depth reader, `model.roi_depth`, which `--depth`,
   the default, adds, and the cross-entropy of the class reader, `model.roi_class`, which `--classes`,
   the default, adds), AdamW with cosine decay, seeded (`--seed`);
3. the detector with the fitted head is written as a new checkpoint: everything but `roi_head.*` is
   the input checkpoint's, and the config gains `roi_head: true` (and `roi_translation`, `roi_depth`,
   `roi_class`).
   A checkpoint without the head (or a reader) gets a fresh one; one with it continues from its head.

With `--val` split folders, the head's read at their true boxes is scored before and after
(rotation error modulo half turns and in full, the half turn right, the refined boxes' IoU at boxes
displaced as in training, the centre read's distance from the projected centre in pixels, the depth
read's error in centimetres, the class read right), printed and written to the JSON beside the checkpoint.

    motpose fit-roi-head --checkpoint runs/synpick_lite/best.pt --data data/synpick_lite_faces/train_pick3 \\
        --val data/synpick_lite_faces_test/test_pick3 --out runs/synpick_lite/best_roi.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from motpose_core.catalog import CatalogError, ObjectCatalog, load_catalog
from motpose_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from motpose_core.data.dataset import PAPER_MIN_VISIB, WindowDataset
from motpose_core.data.reader import DataError, find_sequences, read_sequence
from motpose_core.device import resolve_device
from motpose_core.eval.rotation import (
    rotation_error_deg,
    rotation_error_modulo_half_turns_deg,
    rotation_summary,
)
from motpose_core.memory import release_free_memory
from motpose_core.model.criterion import ROI_ROTATION_LOSSES, SetCriterion
from motpose_core.model.geometry import project
from motpose_core.model.matcher import HungarianMatcher, paired_box_iou
from motpose_core.model.motpose import MOTPose
from motpose_core.model.postprocess import turned_rotations
from motpose_core.model.roi import displaced_boxes
from motpose_core.model.roi_head import centre_pixels
from motpose_core.train.config import ConfigError

LOSS_KEYS = ("loss_roi_bbox", "loss_roi_giou", "loss_roi_rot", "loss_roi_half_turn")
TRANSLATION_KEY = "loss_roi_trans"  # with the head's translation reader (--translation, the default)
DEPTH_KEY = "loss_roi_depth"  # with the head's depth reader (--depth, the default)
CLASS_KEY = "loss_roi_cls"  # with the head's class reader (--classes, the default)
# each optional reader: its StageConfig switch (its weight is `<switch>_weight`) and its loss key
READER_LOSSES = (("translation", TRANSLATION_KEY), ("depth", DEPTH_KEY), ("classes", CLASS_KEY))
# the RoI losses' weights with the Frobenius rotation loss, the stage's best in its sweep
# (docs/EXPERIMENTS.md, 2026-12-24 (2)); with ploss the detector A/B's were 5, 2, 100, 1
DEFAULT_WEIGHTS = (5.0, 2.0, 1.0, 1.0)
TRIM_EVERY = 64  # frames between `release_free_memory` calls while the maps are collected


@dataclass(frozen=True)
class StageConfig:
    """The fitting's settings (each checked by `validate`, which names the bad option)."""

    steps: int = 9600  # 4,800 read ADD(-S) 2.6 lower (docs/EXPERIMENTS.md, 2026-12-25 (5))
    frames_per_step: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    box_noise: float = 0.15
    rotation_loss: str = "frobenius"
    weights: tuple[float, float, float, float] = DEFAULT_WEIGHTS
    stride: int = 1
    min_visib: float = PAPER_MIN_VISIB
    seed: int = 0
    translation: bool = True
    translation_weight: float = 1.0
    depth: bool = True
    depth_weight: float = 1.0
    classes: bool = True
    classes_weight: float = 1.0

    def validate(self) -> None:
        for name in ("steps", "frames_per_step", "stride"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be a whole number >= 1, got {value!r}")
        if not self.lr > 0:
            raise ConfigError(f"--lr must be positive, got {self.lr}")
        if self.weight_decay < 0:
            raise ConfigError(f"--weight-decay must be >= 0, got {self.weight_decay}")
        if not 0 <= self.box_noise < 1:
            raise ConfigError(f"--box-noise must be in [0, 1), got {self.box_noise}")
        if self.rotation_loss not in ROI_ROTATION_LOSSES:
            raise ConfigError(f"--rotation-loss must be one of {', '.join(ROI_ROTATION_LOSSES)}, "
                              f"got {self.rotation_loss!r}")
        if len(self.weights) != len(LOSS_KEYS) or min(self.weights) <= 0:
            raise ConfigError(f"--weights must be {len(LOSS_KEYS)} positive numbers (box L1, GIoU, rotation, "
                              f"half turn), got {list(self.weights)}")
        if not 0 <= self.min_visib <= 1:
            raise ConfigError(f"--min-visib must be in [0, 1], got {self.min_visib}")
        for name, _ in READER_LOSSES:
            weight = getattr(self, f"{name}_weight")
            if not weight > 0:
                raise ConfigError(f"--{name}-weight must be positive, got {weight}")
        if self.depth and not self.translation:
            raise ConfigError("--depth needs --translation (the depth is taken on the centre's ray)")

    def loss_weights(self) -> dict[str, float]:
        """The weight of each RoI loss the fit sums (the translation's with a translation reader, the
        depth's with a depth reader, the class's with a class reader)."""
        weights = dict(zip(LOSS_KEYS, self.weights, strict=True))
        for name, key in READER_LOSSES:
            if getattr(self, name):
                weights[key] = getattr(self, f"{name}_weight")
        return weights


@dataclass
class FrameMaps:
    """The frozen RoI maps of frames that show objects: maps (F, C, h8, w8) float16 and per frame
    its targets ("labels" (G,), "boxes" (G, 4) cxcywh, "R" (G, 3, 3), "t" (G, 3), "K" (3, 3))."""

    maps: torch.Tensor
    targets: list[dict[str, torch.Tensor]]


def with_roi_head(model: MOTPose, translation: bool = False, depth: bool = False,
                  classes: bool = False) -> MOTPose:
    """`model` if it has the RoI head (and, with `translation` / `depth` / `classes`, its translation /
    depth / class reader), else the same detector with a fresh head or readers (every other weight
    copied, in the same mode; new readers' last layers are zero: the query's box, no rotation, the
    centre of the box, the prior depth, every class alike)."""
    wanted = {"roi_head": True, "roi_translation": translation or model.cfg.roi_translation,
              "roi_depth": depth or model.cfg.roi_depth, "roi_class": classes or model.cfg.roi_class}
    if all(getattr(model.cfg, key) == value for key, value in wanted.items()):
        return model
    cfg = dataclasses.replace(model.cfg, **wanted)
    grown = MOTPose(cfg, load_pretrained=False)  # its weights are the model's
    missing, unexpected = grown.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(not key.startswith("roi_head.") for key in missing):
        raise CheckpointError(f"adding the RoI head: unexpected {unexpected}, missing {missing}")
    return grown.to(next(model.parameters()).device).train(model.training)


@torch.no_grad()
def collect_maps(model: MOTPose, dataset: WindowDataset, device: torch.device,
                 progress: bool = True) -> FrameMaps:
    """The frozen model's RoI map of each single-frame item of `dataset` that shows an object."""
    model.eval()
    maps: torch.Tensor | None = None  # (F, C, h8, w8) filled in place: no tensor per frame, no copy
    targets = []
    for i in tqdm(range(len(dataset)), desc="RoI maps", unit="frame", disable=not progress, leave=False):
        images, frame_targets = dataset[i]  # (1, 3, H, W), [dict]
        target = frame_targets[0]
        if len(target["labels"]) == 0:
            continue
        fine = model.roi_map(images.to(device))[0]  # (C, h8, w8)
        if maps is None:
            maps = torch.empty((len(dataset), *fine.shape), dtype=torch.float16)
        maps[len(targets)] = fine
        targets.append({key: target[key] for key in ("labels", "boxes", "R", "t", "K")})
        if len(targets) % TRIM_EVERY == 0:
            release_free_memory()
    release_free_memory()
    if maps is None:
        raise DataError("fit-roi-head: no frame shows an object of at least --min-visib visibility")
    return FrameMaps(maps[:len(targets)], targets)


def lr_factor(step: int, steps: int) -> float:
    """Cosine decay from 1 to 0 over `steps`."""
    return 0.5 * (1.0 + math.cos(math.pi * min(step, steps) / steps))


def fit_roi_head(model: MOTPose, frames: FrameMaps, criterion: SetCriterion, cfg: StageConfig,
                 device: torch.device, progress: bool = True) -> list[dict[str, float]]:
    """Fit `model.roi_head` (the rest frozen) on `frames`; the mean losses of every 100 steps."""
    model.eval().requires_grad_(False)
    head = model.roi_head.train().requires_grad_(True)
    optimizer = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    generator = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)  # the boxes' displacement (boxed_roi): the same fit whatever ran before
    count = len(frames.targets)
    weights = cfg.loss_weights()
    log, window = [], []
    for step in tqdm(range(cfg.steps), desc="fit RoI head", unit="step", disable=not progress):
        for group in optimizer.param_groups:
            group["lr"] = cfg.lr * lr_factor(step, cfg.steps)
        pick = torch.randint(count, (min(cfg.frames_per_step, count),), generator=generator).tolist()
        maps = frames.maps[pick].to(device).float()  # (B, C, h8, w8)
        targets = [{k: v.to(device) for k, v in frames.targets[i].items()} for i in pick]
        read = model.boxed_roi(maps, [t["boxes"] for t in targets], cfg.box_noise,
                               torch.stack([t["K"] for t in targets]))
        losses = criterion.roi_losses(read, targets)
        total = sum(w * losses[key] for key, w in weights.items())
        if not torch.isfinite(total):
            raise FloatingPointError(f"fit-roi-head: the loss is not finite at step {step + 1} (lower --lr?)")
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        window.append({key: float(losses[key].detach()) for key in weights})
        if len(window) == 100 or step == cfg.steps - 1:
            log.append({"step": step + 1, **{k: float(np.mean([w[k] for w in window])) for k in weights}})
            window = []
    model.eval()
    return log


@torch.no_grad()
def score_roi_head(model: MOTPose, frames: FrameMaps, box_noise: float, device: torch.device,
                   seed: int = 0) -> dict[str, float | int]:
    """The head's read at every true box of `frames`: median rotation error modulo half turns and in
    full (turned by its most likely half turn), the fraction under 30 deg modulo half turns, the half
    turn right, and the mean IoU of boxes displaced by `box_noise` before and after its refinement;
    with a translation reader, the median distance in pixels of its centre read at those displaced
    boxes from the projected centre (and that of the displaced boxes' own centres); with a depth
    reader, the median error in centimetres of its depth read there; with a class reader, how often its
    most likely class there is the object's."""
    model.eval()
    generator = torch.Generator().manual_seed(seed)
    rows, classes = [], []
    for i, target in enumerate(frames.targets):
        maps = frames.maps[i:i + 1].to(device).float()
        read = model.boxed_roi(maps, [target["boxes"].to(device)], 0.0)
        R = turned_rotations({"pred_R": read["R"], "pred_half_turn": read["half_turn"]})  # (G, 3, 3)
        R_gt = target["R"].double().numpy()
        shown = displaced_boxes(target["boxes"], box_noise, generator)
        at_shown = model.boxed_roi(maps, [shown.to(device)], 0.0, target["K"][None].to(device))
        truth = target["boxes"].float()
        ious = [paired_box_iou(boxes.float(), truth).double().numpy()
                for boxes in (shown, at_shown["boxes"].cpu())]
        row = [rotation_error_modulo_half_turns_deg(R, R_gt), rotation_error_deg(R, R_gt), *ious]
        if "centre" in at_shown:
            row += centre_errors(at_shown, shown, target, model.cfg.image_size)
        if "depth" in at_shown:
            row.append(100 * (at_shown["depth"].cpu().double() - target["t"][:, 2].double()).abs().numpy())
        if "class_logits" in at_shown:
            right = at_shown["class_logits"].argmax(-1).cpu() == target["labels"]
            classes.append(right.double().numpy())
        rows.append(np.stack(row, -1))
    table = np.concatenate(rows)  # (objects, 4 (+ 2 (+ 1)))
    out = {"objects": len(table), **rotation_summary(table[:, 1], table[:, 0]),
           "box_iou_displaced": float(table[:, 2].mean()), "box_iou_refined": float(table[:, 3].mean())}
    if table.shape[1] > 4:
        out.update(centre_px=float(np.median(table[:, 4])), box_centre_px=float(np.median(table[:, 5])))
    if table.shape[1] > 6:
        out["depth_cm"] = float(np.median(table[:, 6]))
    if classes:
        out["class_right"] = float(np.concatenate(classes).mean())
    return out


def centre_errors(read: dict[str, torch.Tensor], shown: torch.Tensor, target: dict[str, torch.Tensor],
                  image_size: tuple[int, int]) -> list[np.ndarray]:
    """Per object, the distance in pixels from the projection of its true translation of the RoI head's
    centre read (`boxed_roi` with "centre", at the boxes `shown` (G, 4)) and of the centre of `shown`."""
    truth = project(target["t"].float()[:, None], target["K"].float())[:, 0]  # (G, 2) pixels
    read_px = centre_pixels(read["boxes"].cpu().float(), read["centre"].cpu().float(), image_size)
    box_px = centre_pixels(shown.float(), torch.zeros(len(shown), 2), image_size)
    return [(px - truth).norm(dim=-1).double().numpy() for px in (read_px, box_px)]


def describe(row: dict[str, float | int]) -> str:
    """One line of a `score_roi_head` row."""
    return (f"rotation {row['rotation_deg_modulo_half_turns']:.1f} deg modulo half turns "
            f"({100 * row['rotation_under_30_deg']:.0f} % under 30), {row['rotation_deg']:.1f} in full "
            f"(half turn right {100 * row['half_turn_right']:.0f} %), box IoU {row['box_iou_displaced']:.2f} "
            f"-> {row['box_iou_refined']:.2f}"
            + (f", centre {row['centre_px']:.1f} px off (the box's {row['box_centre_px']:.1f})"
               if "centre_px" in row else "")
            + (f", depth {row['depth_cm']:.2f} cm off" if "depth_cm" in row else "")
            + (f", class right {100 * row['class_right']:.0f} %" if "class_right" in row else "")
            + f", {row['objects']} objects")


def split_dataset(folders: list[str], model: MOTPose, catalog: ObjectCatalog, stride: int,
                  min_visib: float) -> WindowDataset:
    """Single frames (every `stride`-th) of every sequence under the split (or sequence) folders."""
    sequences = [read_sequence(path, catalog=catalog)
                 for folder in folders for path in find_sequences(folder)]
    return WindowDataset(sequences, window=1, stride=stride, image_size=model.cfg.image_size, catalog=catalog,
                         min_visib=min_visib)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = StageConfig()
    parser.add_argument("--checkpoint", required=True, help="the trained detector (a training checkpoint)")
    parser.add_argument("--data", nargs="+", required=True, help="split folders whose frames fit the head")
    parser.add_argument("--val", nargs="*", default=[], help="split folders whose frames score the head")
    parser.add_argument("--out", required=True, help="the checkpoint to write (its JSON summary beside it)")
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--frames-per-step", type=int, default=defaults.frames_per_step,
                        help="frames whose true boxes each step reads")
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--weight-decay", type=float, default=defaults.weight_decay)
    parser.add_argument("--box-noise", type=float, default=defaults.box_noise,
                        help="true boxes displaced as a detector's: centres by this x the size, sides by "
                             "exp(this x N(0, 1))")
    parser.add_argument("--rotation-loss", choices=ROI_ROTATION_LOSSES, default=defaults.rotation_loss,
                        help="frobenius: the squared Frobenius distance to the nearest half turn of the "
                             "truth, every object alike; ploss: PLoss to the nearest half turn (ShapeMatch-"
                             "loss for symmetric objects), as model.roi_head trains by default")
    parser.add_argument("--weights", type=float, nargs=4, default=list(defaults.weights),
                        metavar=("BOX", "GIOU", "ROT", "TURN"), help="the RoI losses' weights")
    parser.add_argument("--translation", action=argparse.BooleanOptionalAction, default=defaults.translation,
                        help="add the head's reader of the projected centre (model.roi_translation) where "
                             "the detector has none (the default: +3.6 ADD(-S) AUC in docs/EXPERIMENTS.md, "
                             "2026-12-24 (3)); a detector's own reader is fitted in any case")
    parser.add_argument("--translation-weight", type=float, default=defaults.translation_weight,
                        help="the translation loss's weight (loss.weights.roi_trans)")
    parser.add_argument("--depth", action=argparse.BooleanOptionalAction, default=None,
                        help="add the head's depth reader (model.roi_depth) where the detector has none "
                             "(the default with --translation: +5.3 ADD(-S) AUC in docs/EXPERIMENTS.md, "
                             "2026-12-24 (4)); a detector's own reader is fitted in any case")
    parser.add_argument("--depth-weight", type=float, default=defaults.depth_weight,
                        help="the depth loss's weight (loss.weights.roi_depth)")
    parser.add_argument("--classes", action=argparse.BooleanOptionalAction, default=defaults.classes,
                        help="add the head's class reader (model.roi_class) where the detector has none "
                             "(the default: +4.8 ADD(-S) AUC, AP 0.47 -> 0.54 in docs/EXPERIMENTS.md, "
                             "2026-12-24 (4)); a detector's own reader is fitted in any case")
    parser.add_argument("--classes-weight", type=float, default=defaults.classes_weight,
                        help="the class loss's weight (loss.weights.roi_cls)")
    parser.add_argument("--stride", type=int, default=defaults.stride, help="every N-th frame of --data")
    parser.add_argument("--min-visib", type=float, default=defaults.min_visib,
                        help="objects less visible than this are left out")
    parser.add_argument("--seed", type=int, default=defaults.seed,
                        help="seeds a fresh head's weights, the frames drawn and the boxes' displacement")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = StageConfig(args.steps, args.frames_per_step, args.lr, args.weight_decay, args.box_noise,
                          args.rotation_loss, tuple(args.weights), args.stride, args.min_visib, args.seed,
                          args.translation, args.translation_weight,
                          args.translation if args.depth is None else args.depth, args.depth_weight,
                          args.classes, args.classes_weight)
        cfg.validate()
        summary = fit_stage(args.checkpoint, args.data, args.val, args.out, cfg, args.device,
                            progress=not args.no_progress)
    except (ConfigError, CheckpointError, CatalogError, DataError, ValueError, FloatingPointError) as exc:
        print(f"motpose fit-roi-head: {exc}", file=sys.stderr)
        return 2
    for name in ("before", "after"):
        for folder, row in summary["val"].get(name, {}).items():
            print(f"{name:6s} {folder}: {describe(row)}")
    print(f"wrote {args.out} ({summary['frames']} frames, {cfg.steps} steps, {summary['time_s']:.0f} s)")
    return 0


def fit_stage(checkpoint: str, data: list[str], val: list[str], out: str, cfg: StageConfig,
              device_name: str = "cpu", progress: bool = True) -> dict:
    """The whole stage (module docstring): returns the summary it writes beside `out`."""
    started = time.monotonic()
    device = resolve_device(device_name)
    model, _, extra = load_checkpoint(checkpoint, device)
    torch.manual_seed(cfg.seed)  # a fresh head's weights: the same whatever ran before
    model = with_roi_head(model.float(), cfg.translation, cfg.depth, cfg.classes)
    # a detector's own readers are fitted too
    cfg = dataclasses.replace(cfg, translation=model.cfg.roi_translation, depth=model.cfg.roi_depth,
                              classes=model.cfg.roi_class)
    catalog = load_catalog()
    criterion = SetCriterion.from_catalog(catalog, HungarianMatcher(), rotation_half_turns=True,
                                          roi_rotation=cfg.rotation_loss,
                                          image_size=model.cfg.image_size).to(device)
    frames = collect_maps(model, split_dataset(data, model, catalog, cfg.stride, cfg.min_visib), device,
                          progress)
    held_out = {folder: collect_maps(model, split_dataset([folder], model, catalog, 1, cfg.min_visib),
                                     device, progress) for folder in val}
    before = {f: score_roi_head(model, m, cfg.box_noise, device) for f, m in held_out.items()}
    log = fit_roi_head(model, frames, criterion, cfg, device, progress)
    after = {f: score_roi_head(model, m, cfg.box_noise, device) for f, m in held_out.items()}
    summary = {"checkpoint": str(checkpoint), "data": data, "frames": len(frames.targets),
               "settings": dataclasses.asdict(cfg), "losses": log, "val": {"before": before, "after": after},
               "time_s": round(time.monotonic() - started, 1)}
    save_checkpoint(out, model, model.cfg, extra={**extra, "roi_stage": summary})
    Path(out).with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
