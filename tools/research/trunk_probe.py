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
rotations' mean).

`--box-noise SIGMA` samples (and expresses the keypoints) at boxes displaced from the true ones as
a detector's are: each centre moved by SIGMA times the box size (normal, per axis) and each side
scaled by exp(SIGMA x a standard normal), on the training and the test objects alike (the printout
gives the boxes' mean IoU with the true ones).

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
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from motpose_core.catalog import ObjectCatalog, load_catalog
from motpose_core.eval.rotation import HALF_TURNS, rotation_error_modulo_half_turns_deg
from motpose_core.model.backbone import ResNet, load_torchvision_weights, zero_init_residuals
from motpose_core.model.dense_trunk import DenseTrunk
from motpose_core.model.geometry import rot6d_to_matrix
from motpose_core.model.heads import MLP, NUM_KEYPOINTS
from motpose_core.model.preprocess import normalize_images
from motpose_core.model.roi import GRID, REDUCED_CHANNELS, box_grid, displaced_boxes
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
def collect(body: nn.Module, frames: Sequence[tuple[torch.Tensor, list[dict]]],
            catalog: ObjectCatalog, dense: DenseTrunk | None = None,
            box_noise: float = 0.0) -> dict[str, torch.Tensor]:
    """The visible objects of single-frame items ((1, 3, H, W) images, [target dict]): fine (M, C2, S,
    S) and last (M, C, S, S) patches at the true boxes (with `box_noise`, displaced ones:
    `displaced_boxes`; with `dense`, also its coords (M, 4, S, S)), those boxes (M, 4), their IoU
    with the true ones (M,), keypoints_gt (M, 32, 2), K (M, 3, 3), R_gt (M, 3, 3), size (M, 3) m."""
    generator = torch.Generator().manual_seed(0)
    parts = []
    for i in tqdm(range(len(frames)), desc="features", unit="frame", leave=False):
        images, targets = frames[i]
        target = targets[-1]
        if len(target["labels"]) == 0:
            continue
        normalised = normalize_images(images[-1:])
        last, fine = body.forward_with_stride8(normalised)  # (1, C, ...), (1, C2, ...)
        sizes = [catalog[int(label) + 1].size_m for label in target["labels"]]  # class = obj_id - 1
        boxes = displaced_boxes(target["boxes"], box_noise, generator)
        part = {"fine": sample_boxes(fine.contiguous(), boxes),
                "last": sample_boxes(last.contiguous(), boxes),
                "boxes": boxes, "iou": keypoint_probe.paired_iou(boxes, target["boxes"]),
                "keypoints_gt": target["keypoints"],
                "K": target["K"].expand(len(sizes), 3, 3), "R_gt": target["R"],
                "size": torch.tensor(np.array(sizes), dtype=torch.float32).reshape(-1, 3)}
        if dense is not None:
            part["coords"] = sample_boxes(dense_map(dense, normalised), boxes)
        parts.append(part)
    if not parts:
        raise SystemExit("trunk_probe: no visible objects in these frames")
    return {key: torch.cat([p[key] for p in parts]).float() for key in parts[0]}


TARGETS = ("keypoints", "rotation")
HEADS = ("mlp", "conv")
CONV_CHANNELS = 64


def conv_head(channels: int) -> nn.Sequential:
    """(M, channels, S, S) -> (M, 2 CONV_CHANNELS ceil(S / 2)^2): 3 x 3 convolutions, the last of stride 2."""
    return nn.Sequential(nn.Conv2d(channels, CONV_CHANNELS, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(CONV_CHANNELS, CONV_CHANNELS, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(CONV_CHANNELS, 2 * CONV_CHANNELS, 3, stride=2, padding=1), nn.ReLU(),
                         nn.Flatten(1))


class RoIProbe(nn.Module):
    """Patches at the boxes -> (M, 32, 2) keypoints, offsets from the box centre in box units, or with
    target "rotation" (M, 3, 3) rotations."""

    def __init__(self, channels: dict[str, int], hidden: int = 256, target: str = "keypoints",
                 head: str = "mlp") -> None:
        """`channels`: the channel count of each sampled map the probe reads, by its key in the objects;
        `head`: mlp (the MLP reads the flattened reduced patches) or conv (`conv_head` first)."""
        super().__init__()
        self.target = target
        self.reduce = nn.ModuleDict({name: nn.Conv2d(count, REDUCED_CHANNELS, 1)
                                     for name, count in channels.items()})
        out = NUM_KEYPOINTS * 2 if target == "keypoints" else 6
        reduced = len(channels) * REDUCED_CHANNELS
        self.conv = conv_head(reduced) if head == "conv" else None
        width = 2 * CONV_CHANNELS * ((GRID + 1) // 2) ** 2 if head == "conv" else reduced * GRID * GRID
        self.mlp = MLP(width, hidden, out, 3)

    def forward(self, objects: dict[str, torch.Tensor]) -> torch.Tensor:
        patches = torch.cat([reduce(objects[name]) for name, reduce in self.reduce.items()], 1) # (M, R, S, S)
        out = self.mlp(patches.flatten(1) if self.conv is None else self.conv(patches))
        if self.target == "rotation":
            return rot6d_to_matrix(out)  # (M, 3, 3)
        offsets = out.unflatten(-1, (NUM_KEYPOINTS, 2))  # (M, 32, 2)
        boxes = objects["boxes"]
        return boxes[:, None, :2] + boxes[:, None, 2:] * offsets


def half_turn_loss(R: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Mean over (M, 3, 3) pairs of the squared Frobenius distance to the nearest half turn of R_gt."""
    turns = torch.as_tensor(HALF_TURNS, dtype=R.dtype)  # (4, 3, 3)
    distances = ((R[:, None] - R_gt[:, None] @ turns) ** 2).sum((-1, -2))  # (M, 4)
    return distances.min(dim=1).values.mean()


def _rows(objects: dict[str, torch.Tensor], index: torch.Tensor) -> dict[str, torch.Tensor]:
    return {key: value[index] for key, value in objects.items()}


def fit_probe(objects: dict[str, torch.Tensor], maps: str, steps: int, lr: float, batch: int = 256,
              seed: int = 0, target: str = "keypoints", head: str = "mlp") -> RoIProbe:
    """A fresh RoIProbe fitted to the keypoints (or rotations) of `objects` (minibatches of `batch`)."""
    if maps not in MAPS:
        raise ValueError(f"maps must be one of {', '.join(MAPS)}, got {maps!r}")
    if target not in TARGETS:
        raise ValueError(f"target must be one of {', '.join(TARGETS)}, got {target!r}")
    if head not in HEADS:
        raise ValueError(f"head must be one of {', '.join(HEADS)}, got {head!r}")
    torch.manual_seed(seed)
    probe = RoIProbe({name: objects[name].shape[1] for name in MAPS[maps]}, target=target, head=head)
    optimiser = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, max(1, steps))
    count = len(objects["boxes"])
    for _ in tqdm(range(steps), desc="probe", unit="step", leave=False):
        rows = _rows(objects, torch.randint(count, (min(batch, count),)))
        if target == "rotation":
            loss = half_turn_loss(probe(rows), rows["R_gt"])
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
    turns (degrees) and the fraction under 30 degrees."""
    with torch.no_grad():
        R = probe(objects).double().numpy()
    R_gt = objects["R_gt"].double().numpy()

    def summary(pred: np.ndarray) -> dict:
        errors = rotation_error_modulo_half_turns_deg(pred, R_gt)
        return {"rotation_deg_modulo_half_turns": float(np.median(errors)),
                "rotation_under_30_deg": float(np.mean(errors < 30.0))}

    return {"objects": len(R), "probe": summary(R),
            "constant": summary(np.broadcast_to(constant, R_gt.shape).copy())}


def mean_rotation(R: np.ndarray) -> np.ndarray:
    """(M, 3, 3) -> their chordal mean (3, 3)."""
    U, _, Vt = np.linalg.svd(R.mean(axis=0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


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
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--batch", type=int, default=256, help="objects per minibatch step")
    parser.add_argument("--target", choices=TARGETS, default="keypoints",
                        help="what the probe is fitted to: the IBB keypoints, or the rotation (module doc)")
    parser.add_argument("--head", choices=HEADS, default="mlp",
                        help="the probe's reader of the patch: mlp, or conv (3x3 convolutions first)")
    parser.add_argument("--box-noise", type=float, default=0.0,
                        help="read at boxes displaced as a detector's (module doc); 0: the true boxes")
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
    train = collect(body, windows(args.train, args.sequences, args.stride), catalog, dense, args.box_noise)
    test = collect(body, windows(args.test, args.test_sequences, args.test_stride), catalog, dense,
                   args.box_noise)
    print(f"boxes: mean IoU with the true ones {train['iou'].mean():.2f} (train), "
          f"{test['iou'].mean():.2f} (test)")
    probe = fit_probe(train, args.maps, args.steps, args.lr, args.batch, target=args.target, head=args.head)
    if args.target == "rotation":
        constant = mean_rotation(train["R_gt"].double().numpy())
        rows = {name: evaluate_rotation(probe, objects, constant)
                for name, objects in (("train", train), ("test", test))}
        for name, row in rows.items():
            for guess in ("constant", "probe"):
                deg, under = row[guess]["rotation_deg_modulo_half_turns"], row[guess]["rotation_under_30_deg"]
                print(f"{name:5s} {guess:8s} rotation {deg:.0f} deg modulo half turns "
                      f"({100 * under:.0f} % under 30), {row['objects']} objects")
    else:
        rows = {name: evaluate(probe, objects, args.image_size)
                for name, objects in (("train", train), ("test", test))}
        keypoint_probe.print_rows(rows, ("collapsed", "probe"))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"trunk": args.trunk, "train": args.train, "test": args.test,
                                        "maps": args.maps, "steps": args.steps, "lr": args.lr,
                                        "batch": args.batch, "target": args.target, "head": args.head,
                                        "box_noise": args.box_noise,
                                        "box_iou": {"train": float(train["iou"].mean()),
                                                    "test": float(test["iou"].mean())}, **rows},
                                       indent=2) + "\n")


if __name__ == "__main__":
    main()
