"""Does a trunk's feature map hold each object's keypoints inside its true box? A probe of what a
`motpose pretrain` trunk gives the detector's RoI features (`model.roi`) to read, apart from how
well any detector has been trained on it.

The trunk (a trunk.pt of `motpose pretrain`, or `random`: the weights a detector trained from
scratch starts with) is frozen. For every visible object of the frames of a training folder, its
stride-8 map (layer2, what `model.roi` samples) and, with `--maps both`, its last stage's map are
sampled on `model.roi`'s S x S grid inside the object's true box. With `--maps coords` the file is a
pretraining run's last.pt and the probe reads what its dense head predicts instead: the normalised
object coordinates and the foreground probability per stride-8 cell (4 channels), a geometric map
rather than 128 channels of appearance. A fresh probe of RoIFeatures'
shape (a 1x1 reduction per map, then an MLP) is fitted to the objects' IBB keypoints as offsets in
their boxes (minibatch AdamW, the criterion's keypoint L1) and judged on the training objects and
on a test folder's by `keypoint_probe.py`'s columns (keypoint L1, spread, PnP rotation modulo half
turns), against the collapsed guess (every point at the box centre).

`--target rotation` fits the same probe shape to the object's rotation instead (a 6-D output, Zhou
et al., the loss the squared Frobenius distance to the nearest of the true rotation's half turns): a
learned read of the rotation from the patch, as GDR-Net's Patch-PnP reads it from dense
correspondences, judged by the error modulo half turns against a constant guess (the training
rotations' mean). `--rotation-loss detector` fits it with the detector's rotation loss instead (the
paper's PLoss, ShapeMatch-loss for the catalogue's symmetric objects), which does not forgive a
half turn. `--half-turn-class` adds 4 logits of which half turn of that rotation is the object's (a
classifier of what the half-turn loss forgives, trained by cross-entropy to the nearest one): the
rotation in full, as ADD (not ADD-S) needs it, is the read turned by the most likely half turn.

`--box-noise SIGMA` samples (and expresses the keypoints) at boxes displaced from the true ones as
a detector's are: each centre moved by SIGMA times the box size (normal, per axis) and each side
scaled by exp(SIGMA x a standard normal), on the training and the test objects alike (the printout
gives the boxes' mean IoU with the true ones).

`--target box` fits it to the true box instead (R-CNN's deltas from the sampled box: the centre
moved in box units, the sides scaled; the loss L1 in units of the sampled box), judged by the mean
IoU with the true boxes before and after. `--refine` (with `--box-noise`) first fits such a box probe,
samples the objects again at its refined boxes and reads the target there: a two-stage detector's RoI
head, which corrects the box before it reads the object inside.

`--head conv` puts three 3 x 3 convolutions (the last of stride 2) between the reduction and the MLP,
as Mask R-CNN's RoI heads have: a reader whose filters find a face's mark wherever the (displaced) box
put it in the patch, where the MLP of the flattened patch ties every weight to one grid position.

A probe far below the collapsed guess on the test objects means the trunk's map carries the
orientation where a detector's RoI features can read it; one that fits the training objects only
means the map tells the scenes apart but holds no orientation that generalises.

    .venv/bin/python tools/research/trunk_probe.py runs/pretrain_lite/trunk.pt \\
        --train data/synpick_lite_faces/train_pick3 --test data/ab_faces_test/test_pick3 --out probe.json
    .venv/bin/python tools/research/trunk_probe.py random --train ... --test ...   # the reference
    .venv/bin/python tools/research/trunk_probe.py runs/pretrain_lite/last.pt --maps coords --train ...
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from motpose_core.catalog import ObjectCatalog, load_catalog
from motpose_core.eval.rotation import (
    rotation_error_deg,
    rotation_error_modulo_half_turns_deg,
    rotation_summary,
)
from motpose_core.geometry import HALF_TURNS
from motpose_core.model.backbone import ResNet, load_torchvision_weights, zero_init_residuals
from motpose_core.model.criterion import SetCriterion, half_turn_frobenius, nearest_half_turn
from motpose_core.model.dense_trunk import DenseTrunk
from motpose_core.model.geometry import rot6d_to_matrix
from motpose_core.model.heads import MLP, NUM_KEYPOINTS
from motpose_core.model.matcher import HungarianMatcher, paired_box_iou
from motpose_core.model.preprocess import normalize_images
from motpose_core.model.roi import GRID, REDUCED_CHANNELS, box_grid, displaced_boxes
from motpose_core.model.roi_head import CONV_CHANNELS, conv_reader, refine_boxes
from motpose_core.torchfile import read_torch_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
import keypoint_probe  # its summary columns, windows and printout, shared

# the sampled maps each choice reads: layer2 alone (as model.roi), layer2 and the last stage, or the
# dense head's coordinates and foreground probability
MAPS = {"fine": ("fine",), "both": ("fine", "last"), "coords": ("coords",)}


def load_trunk(spec: str, backbone: str, stages: int) -> ResNet:
    """A frozen GroupNorm trunk: the torchvision-named state dict file `spec`, or `random` (the
    from-scratch detector's start: residual branches zeroed past the frozen layer1)."""
    body = ResNet(backbone, "group", stages)
    if spec == "random":
        zero_init_residuals(body, skip_layer1=True)
    else:
        load_torchvision_weights(body, spec)
    return body.float().eval().requires_grad_(False)


def load_dense_trunk(path: str, num_classes: int) -> DenseTrunk:
    """A frozen DenseTrunk (trunk and dense head) from a `motpose pretrain` last.pt."""
    state = read_torch_file(Path(path), "--maps coords: a motpose pretrain last.pt", SystemExit)
    try:
        model = json.loads(state["config"])["model"]
        dense = DenseTrunk(model["backbone"], model["backbone_norm"], model["backbone_stages"], num_classes)
        dense.load_state_dict(state["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise SystemExit(f"trunk_probe: {path}: not a motpose pretrain last.pt ({exc})") from exc
    return dense.float().eval().requires_grad_(False)


def dense_map(dense: DenseTrunk, images: torch.Tensor) -> torch.Tensor:
    """Normalised images (1, 3, H, W) -> (1, 4, h8, w8): the dense head's object coordinates and its
    foreground probability (1 - the no-object class's) per stride-8 cell."""
    logits, coords = dense(images)  # (1, h8, w8, C+1), (1, h8, w8, 3)
    foreground = 1.0 - logits.softmax(-1)[..., -1:]  # the last class is no-object
    return torch.cat([coords, foreground], dim=-1).permute(0, 3, 1, 2).contiguous()


def sample_boxes(feature_map: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """(1, C, h, w) map, (N, 4) cxcywh boxes -> (N, C, S, S): the map on `model.roi`'s grid per box."""
    n = len(boxes)
    grid = box_grid(boxes.float()).reshape(1, n * GRID, GRID, 2)  # (1, N*S, S, 2)
    patches = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros",
                            align_corners=False)  # (1, C, N*S, S)
    return patches[0].unflatten(1, (n, GRID)).permute(1, 0, 2, 3)  # (N, C, S, S)


@torch.no_grad()
def frame_maps(body: nn.Module, frames: Sequence[tuple[torch.Tensor, list[dict]]],
               dense: DenseTrunk | None = None) -> list[tuple[dict[str, torch.Tensor], dict]]:
    """The frozen maps of single-frame items ((1, 3, H, W) images, [target dict]) that show objects:
    per frame {fine (1, C2, h8, w8), last (1, C, h, w)[, coords (1, 4, h8, w8) with `dense`]} and its
    target, so that the objects can be sampled again at other boxes (`--refine`)."""
    maps = []
    for i in tqdm(range(len(frames)), desc="features", unit="frame", leave=False):
        images, targets = frames[i]
        if len(targets[-1]["labels"]) == 0:
            continue
        normalised = normalize_images(images[-1:])
        last, fine = body.forward_with_stride8(normalised)  # (1, C, ...), (1, C2, ...)
        frame = {"fine": fine.contiguous(), "last": last.contiguous()}
        if dense is not None:
            frame["coords"] = dense_map(dense, normalised)
        maps.append((frame, targets[-1]))
    if not maps:
        raise SystemExit("trunk_probe: no visible objects in these frames")
    return maps


def sample_objects(maps: Sequence[tuple[dict[str, torch.Tensor], dict]], catalog: ObjectCatalog,
                   box_noise: float = 0.0,
                   boxes: Sequence[torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """The visible objects of `frame_maps`: every map's (M, C, S, S) patches at the true boxes (with
    `box_noise`, displaced ones: `displaced_boxes`; or at the given per-frame `boxes`), those boxes
    (M, 4), the true ones boxes_gt (M, 4), their IoU (M,), labels (M,), keypoints_gt (M, 32, 2), K (M, 3, 3),
    R_gt (M, 3, 3), size (M, 3) m."""
    generator = torch.Generator().manual_seed(0)
    parts = []
    for i, (frame, target) in enumerate(maps):
        sizes = [catalog[int(label) + 1].size_m for label in target["labels"]]  # class = obj_id - 1
        sampled = displaced_boxes(target["boxes"], box_noise, generator) if boxes is None else boxes[i]
        part = {name: sample_boxes(feature_map, sampled) for name, feature_map in frame.items()}
        part.update({"boxes": sampled, "boxes_gt": target["boxes"], "labels": target["labels"],
                     "iou": paired_box_iou(sampled, target["boxes"]),
                     "keypoints_gt": target["keypoints"],
                     "K": target["K"].expand(len(sizes), 3, 3), "R_gt": target["R"],
                     "size": torch.tensor(np.array(sizes), dtype=torch.float32).reshape(-1, 3)})
        parts.append(part)
    return {key: torch.cat([p[key] for p in parts]).float() for key in parts[0]}


def collect(body: nn.Module, frames: Sequence[tuple[torch.Tensor, list[dict]]],
            catalog: ObjectCatalog, dense: DenseTrunk | None = None,
            box_noise: float = 0.0) -> dict[str, torch.Tensor]:
    """`sample_objects` of the frames' `frame_maps`."""
    return sample_objects(frame_maps(body, frames, dense), catalog, box_noise)


TARGETS = ("keypoints", "rotation", "box")
HEADS = ("mlp", "conv")
class RoIProbe(nn.Module):
    """Patches at the boxes -> (M, 32, 2) keypoints, offsets from the box centre in box units; with
    target "rotation" (M, 3, 3) rotations; with target "box" (M, 4) refined cxcywh boxes (the
    centre moved by offsets in box units, the sides scaled by exponentials, as R-CNN's deltas)."""

    def __init__(self, channels: dict[str, int], hidden: int = 256, target: str = "keypoints",
                 head: str = "mlp", half_turn_class: bool = False) -> None:
        """`channels`: the channel count of each sampled map the probe reads, by its key in the objects;
        `head`: mlp (the MLP reads the flattened reduced patches) or conv (`conv_reader` first);
        `half_turn_class` (target rotation): also 4 logits of which half turn of the rotation is meant."""
        super().__init__()
        self.target = target
        self.half_turn_class = half_turn_class
        self.reduce = nn.ModuleDict({name: nn.Conv2d(count, REDUCED_CHANNELS, 1)
                                     for name, count in channels.items()})
        out = {"keypoints": NUM_KEYPOINTS * 2, "rotation": 6, "box": 4}[target]
        out += len(HALF_TURNS) if half_turn_class else 0
        reduced = len(channels) * REDUCED_CHANNELS
        self.conv = conv_reader(reduced) if head == "conv" else None
        width = 2 * CONV_CHANNELS * ((GRID + 1) // 2) ** 2 if head == "conv" else reduced * GRID * GRID
        self.mlp = MLP(width, hidden, out, 3)

    def _out(self, objects: dict[str, torch.Tensor]) -> torch.Tensor:
        patches = torch.cat([reduce(objects[name]) for name, reduce in self.reduce.items()], 1) # (M, R, S, S)
        return self.mlp(patches.flatten(1) if self.conv is None else self.conv(patches))

    def rotation_parts(self, objects: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Target rotation with half_turn_class: the rotation (M, 3, 3) up to a half turn and the
        half turns' logits (M, 4)."""
        out = self._out(objects)
        return rot6d_to_matrix(out[:, :6]), out[:, 6:]

    def forward(self, objects: dict[str, torch.Tensor]) -> torch.Tensor:
        boxes = objects["boxes"]  # (M, 4)
        if self.target == "rotation" and self.half_turn_class:
            R, logits = self.rotation_parts(objects)
            return R @ torch.as_tensor(HALF_TURNS, dtype=R.dtype)[logits.argmax(-1)]  # (M, 3, 3)
        out = self._out(objects)
        if self.target == "rotation":
            return rot6d_to_matrix(out)  # (M, 3, 3)
        if self.target == "box":
            return refine_boxes(boxes, out)
        offsets = out.unflatten(-1, (NUM_KEYPOINTS, 2))  # (M, 32, 2)
        return boxes[:, None, :2] + boxes[:, None, 2:] * offsets


def half_turn_loss(R: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Mean over (M, 3, 3) pairs of the squared Frobenius distance to the nearest half turn of R_gt
    (`criterion.half_turn_frobenius`, the RoI head's `roi_rotation: frobenius`)."""
    return half_turn_frobenius(R, R_gt).mean()


def half_turn_class_loss(R: torch.Tensor, logits: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """`half_turn_loss` plus the cross-entropy of the logits (M, 4) against the half turn that takes R
    to the truth (R_gt = R H_k up to the error: H_k is its own inverse), the class detached from R."""
    nearest = nearest_half_turn(R.detach(), R_gt)  # (M,)
    return half_turn_loss(R, R_gt) + F.cross_entropy(logits, nearest)


def detector_rotation_loss(catalog: ObjectCatalog, num_points: int = 500
                           ) -> Callable[[torch.Tensor, dict[str, torch.Tensor]], torch.Tensor]:
    """The detector's rotation loss as a probe loss (R (M, 3, 3), objects) -> scalar: the mean of
    PLoss, or ShapeMatch-loss for the catalogue's symmetric objects, on their model points
    (`SetCriterion.rotation_loss`)."""
    criterion = SetCriterion.from_catalog(catalog, HungarianMatcher(), num_points=num_points)

    def loss(R: torch.Tensor, objects: dict[str, torch.Tensor]) -> torch.Tensor:
        labels = objects["labels"].long()
        return criterion.rotation_loss(R, objects["R_gt"].float(), labels, half_turns=False).mean()

    return loss


def box_loss(refined: torch.Tensor, objects: dict[str, torch.Tensor]) -> torch.Tensor:
    """L1 of (M, 4) refined boxes to the true ones, in units of the sampled boxes' sides."""
    scale = objects["boxes"][:, 2:].repeat(1, 2)  # (M, 4): w, h, w, h
    return ((refined - objects["boxes_gt"]) / scale).abs().mean()


def _rows(objects: dict[str, torch.Tensor], index: torch.Tensor) -> dict[str, torch.Tensor]:
    return {key: value[index] for key, value in objects.items()}


def fit_probe(objects: dict[str, torch.Tensor], maps: str, steps: int, lr: float, batch: int = 256,
              seed: int = 0, target: str = "keypoints", head: str = "mlp",
              rotation_loss: Callable[[torch.Tensor, dict[str, torch.Tensor]], torch.Tensor] | None = None,
              half_turn_class: bool = False) -> RoIProbe:
    """A fresh RoIProbe fitted to the keypoints (or rotations, or boxes) of `objects` (minibatches of
    `batch`); the rotation by `rotation_loss` (R, objects) -> scalar, by default `half_turn_loss`
    (with `half_turn_class`, `half_turn_class_loss`)."""
    if maps not in MAPS:
        raise ValueError(f"maps must be one of {', '.join(MAPS)}, got {maps!r}")
    if target not in TARGETS:
        raise ValueError(f"target must be one of {', '.join(TARGETS)}, got {target!r}")
    if head not in HEADS:
        raise ValueError(f"head must be one of {', '.join(HEADS)}, got {head!r}")
    torch.manual_seed(seed)
    if half_turn_class and (target != "rotation" or rotation_loss is not None):
        raise ValueError("half_turn_class needs target rotation and the half-turn loss")
    probe = RoIProbe({name: objects[name].shape[1] for name in MAPS[maps]}, target=target, head=head,
                     half_turn_class=half_turn_class)
    optimiser = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, max(1, steps))
    count = len(objects["boxes"])
    for _ in tqdm(range(steps), desc="probe", unit="step", leave=False):
        rows = _rows(objects, torch.randint(count, (min(batch, count),)))
        if half_turn_class:
            loss = half_turn_class_loss(*probe.rotation_parts(rows), rows["R_gt"])
        elif target == "rotation":
            R = probe(rows)
            loss = half_turn_loss(R, rows["R_gt"]) if rotation_loss is None else rotation_loss(R, rows)
        elif target == "box":
            loss = box_loss(probe(rows), rows)
        else:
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


def evaluate_rotation(probe: RoIProbe, objects: dict[str, torch.Tensor], constant: np.ndarray) -> dict:
    """The probe's rotations and the `constant` guess (3, 3) on `objects`: median error modulo half
    turns (degrees), the fraction under 30 degrees, the median full error and the fraction whose
    half turn is right (the full error is the error modulo half turns)."""
    with torch.no_grad():
        R = probe(objects).double().numpy()
    R_gt = objects["R_gt"].double().numpy()

    def summary(pred: np.ndarray) -> dict:
        return rotation_summary(rotation_error_deg(pred, R_gt),
                                rotation_error_modulo_half_turns_deg(pred, R_gt))

    return {"objects": len(R), "probe": summary(R),
            "constant": summary(np.broadcast_to(constant, R_gt.shape).copy())}


def evaluate_box(probe: RoIProbe, objects: dict[str, torch.Tensor]) -> dict:
    """The mean IoU with the true boxes of the sampled boxes and of the probe's refinement of them,
    and the fractions over 0.75."""
    with torch.no_grad():
        refined = paired_box_iou(probe(objects), objects["boxes_gt"])
    return {"objects": len(refined),
            **{name: {"iou": float(iou.mean()), "iou_over_075": float((iou > 0.75).float().mean())}
               for name, iou in (("sampled", objects["iou"]), ("probe", refined))}}


def mean_rotation(R: np.ndarray) -> np.ndarray:
    """(M, 3, 3) -> their chordal mean (3, 3)."""
    U, _, Vt = np.linalg.svd(R.mean(axis=0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def refined_boxes(maps: Sequence[tuple[dict[str, torch.Tensor], dict]], objects: dict[str, torch.Tensor],
                  probe: RoIProbe) -> list[torch.Tensor]:
    """A box probe's refinement of the objects' boxes, split back per frame of `maps`."""
    with torch.no_grad():
        refined = probe(objects)
    return list(refined.split([len(target["boxes"]) for _, target in maps]))


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.partition("x")
    try:
        return int(w), int(h)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from exc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trunk", help="a trunk.pt of motpose pretrain, or 'random'; with --maps coords "
                        "the pretraining's last.pt (trunk and dense head)")
    parser.add_argument("--train", required=True, help="a split folder the probe is fitted on")
    parser.add_argument("--test", required=True, help="a split folder of unseen scenes")
    parser.add_argument("--sequences", type=int, default=256, help="the first N sequences of --train")
    parser.add_argument("--test-sequences", type=int, default=5, help="the first N sequences of --test")
    parser.add_argument("--stride", type=int, default=1, help="every N-th frame of --train")
    parser.add_argument("--test-stride", type=int, default=3, help="every N-th frame of --test")
    parser.add_argument("--maps", choices=MAPS, default="fine",
                        help="fine: layer2 alone, as model.roi; both: and the last stage; coords: the dense "
                             "head's coordinates and foreground")
    parser.add_argument("--steps", type=int, default=3000, help="minibatch steps fitting the probe")
    parser.add_argument("--seed", type=int, default=0,
                        help="the probes' initialisation and minibatch order (the features stay the same)")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch", type=int, default=256, help="objects per minibatch step")
    parser.add_argument("--target", choices=TARGETS, default="keypoints",
                        help="what the probe is fitted to: the IBB keypoints, the rotation, or the true box "
                             "(module doc)")
    parser.add_argument("--head", choices=HEADS, default="mlp",
                        help="the probe's reader of the patch: mlp, or conv (3x3 convolutions first)")
    parser.add_argument("--box-noise", type=float, default=0.0,
                        help="read at boxes displaced as a detector's (module doc); 0: the true boxes")
    parser.add_argument("--rotation-loss", choices=("half-turns", "detector"), default="half-turns",
                        help="the rotation target's loss: the distance to the nearest half turn of the "
                             "truth, or the detector's (PLoss, ShapeMatch-loss for symmetric objects)")
    parser.add_argument("--half-turn-class", action="store_true",
                        help="target rotation: also classify which half turn of its rotation is the object's "
                             "(module doc)")
    parser.add_argument("--refine", action="store_true",
                        help="with --box-noise: first fit a box probe (target box, the same head and steps) "
                             "and read the target at its refined boxes, as a two-stage detector's RoI head")
    parser.add_argument("--backbone", default="resnet18")
    parser.add_argument("--stages", type=int, default=3)
    parser.add_argument("--image-size", type=_size, default=(320, 240), help="WIDTHxHEIGHT")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if min(args.steps, args.sequences, args.test_sequences, args.stride, args.test_stride, args.batch) < 1:
        parser.error("--steps, --sequences, --test-sequences, --stride, --test-stride and --batch must be "
                     "at least 1")
    catalog = load_catalog()
    dense = load_dense_trunk(args.trunk, catalog.num_classes) if args.maps == "coords" else None
    body = dense.body if dense is not None else load_trunk(args.trunk, args.backbone, args.stages)
    windows = lambda folder, count, stride: keypoint_probe.split_windows(  # noqa: E731
        folder, count, 1, stride, args.image_size, catalog, "trunk_probe")
    if args.box_noise < 0:
        parser.error("--box-noise must be at least 0")
    if args.half_turn_class and (args.target != "rotation" or args.rotation_loss != "half-turns"):
        parser.error("--half-turn-class needs --target rotation and --rotation-loss half-turns")
    if args.refine and (args.box_noise == 0 or args.target == "box"):
        parser.error("--refine needs --box-noise above 0 and a target other than box")
    train_maps = frame_maps(body, windows(args.train, args.sequences, args.stride), dense)
    test_maps = frame_maps(body, windows(args.test, args.test_sequences, args.test_stride), dense)
    train = sample_objects(train_maps, catalog, args.box_noise)
    test = sample_objects(test_maps, catalog, args.box_noise)
    print(f"boxes: mean IoU with the true ones {train['iou'].mean():.2f} (train), "
          f"{test['iou'].mean():.2f} (test)")
    refinement = None
    if args.refine:
        box_probe = fit_probe(train, args.maps, args.steps, args.lr, args.batch, args.seed, target="box",
                              head=args.head)
        refinement = {name: evaluate_box(box_probe, objects)
                      for name, objects in (("train", train), ("test", test))}
        train = sample_objects(train_maps, catalog, boxes=refined_boxes(train_maps, train, box_probe))
        test = sample_objects(test_maps, catalog, boxes=refined_boxes(test_maps, test, box_probe))
        print(f"refined boxes: mean IoU {train['iou'].mean():.2f} (train), {test['iou'].mean():.2f} (test)")
    rotation_loss = detector_rotation_loss(catalog) if args.rotation_loss == "detector" else None
    probe = fit_probe(train, args.maps, args.steps, args.lr, args.batch, args.seed, target=args.target,
                      head=args.head, rotation_loss=rotation_loss, half_turn_class=args.half_turn_class)
    if args.target == "rotation":
        constant = mean_rotation(train["R_gt"].double().numpy())
        rows = {name: evaluate_rotation(probe, objects, constant)
                for name, objects in (("train", train), ("test", test))}
        for name, row in rows.items():
            for guess in ("constant", "probe"):
                deg, under = row[guess]["rotation_deg_modulo_half_turns"], row[guess]["rotation_under_30_deg"]
                print(f"{name:5s} {guess:8s} rotation {deg:.0f} deg modulo half turns "
                      f"({100 * under:.0f} % under 30), {row[guess]['rotation_deg']:.0f} deg in full "
                      f"(half turn right: {100 * row[guess]['half_turn_right']:.0f} %), "
                      f"{row['objects']} objects")
    elif args.target == "box":
        rows = {name: evaluate_box(probe, objects) for name, objects in (("train", train), ("test", test))}
        for name, row in rows.items():
            print(f"{name:5s} box IoU {row['sampled']['iou']:.2f} sampled -> {row['probe']['iou']:.2f} "
                  f"refined "
                  f"({100 * row['probe']['iou_over_075']:.0f} % over 0.75), {row['objects']} objects")
    else:
        rows = {name: evaluate(probe, objects, args.image_size)
                for name, objects in (("train", train), ("test", test))}
        keypoint_probe.print_rows(rows, ("collapsed", "probe"))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"trunk": args.trunk, "train": args.train, "test": args.test,
                                        "maps": args.maps, "steps": args.steps, "lr": args.lr,
                                        "batch": args.batch, "target": args.target, "head": args.head,
                                        "box_noise": args.box_noise, "refinement": refinement,
                                        "rotation_loss": args.rotation_loss,
                                        "half_turn_class": args.half_turn_class, "seed": args.seed,
                                        "box_iou": {"train": float(train["iou"].mean()),
                                                    "test": float(test["iou"].mean())}, **rows},
                                       indent=2) + "\n")


if __name__ == "__main__":
    main()
