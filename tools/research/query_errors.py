"""What a checkpoint gets wrong on the queries that Hungarian matching pairs with ground truth (as in
training, no score threshold), over the frames of a data folder: DETR's class_error (% of matched
queries whose top class, no-object included, is wrong), the IBB keypoints' mean distance in pixels
and their spread (mean distance from their centroid) relative to the ground truth's, the rotation
error in degrees (also modulo a box's half turns), the spread of the predicted rotations (their median
angle from their mean, next to the ground truth's) and the translation error in centimetres (medians
over the matched queries), and the matched boxes' IoU with the true ones (a reader of the RoI map reads
at those boxes). A spread far below 1 means the keypoints have collapsed
towards the object's centre: the model cannot tell the object's orientation. For a model with the
keypoint reader, `reader_at_true_boxes` holds what the reader alone reads inside every true box of the
windows' last frames (`MOTPose.read_keypoints`; what its teacher-forced training fits): keypoint
error, spread and the rotation of PnP on those keypoints modulo half turns (failures at 90 deg).
`pnp_rotation_deg_modulo_half_turns` is the same PnP on the matched queries' own keypoints (the node's
`pose_source: pnp`). The rotation is the detections' (`postprocess.turned_rotations`: turned by the
half turn a model with half-turn logits reads). For a model with the RoI head, `roi_head_at_true_boxes`
holds what the head reads inside every true box (`MOTPose.read_roi`; what its training fits):
rotation error in full and modulo half turns, how often its half turn is right, its refined box's IoU.

    .venv/bin/python tools/research/query_errors.py models/motpose_lite.pt \\
        --data data/synpick_lite/train_pick3 --sequences 6 --out results/query_errors_train.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.data.dataset import PAPER_MIN_VISIB, WindowDataset, denormalise_points
from motpose_core.data.reader import find_sequences, read_sequence
from motpose_core.eval.rotation import (
    rotation_error_deg,
    rotation_error_modulo_half_turns_deg,
    rotation_spread_deg,
    rotation_summary,
)
from motpose_core.geometry import keypoint_spread
from motpose_core.model.criterion import class_error
from motpose_core.model.matcher import HungarianMatcher, paired_box_iou
from motpose_core.model.postprocess import turned_rotations

sys.path.insert(0, str(Path(__file__).resolve().parent))
import keypoint_probe  # its PnP errors and paired IoU, shared


def pnp_errors(kp: np.ndarray, labels: torch.Tensor, R_gt: np.ndarray, K: torch.Tensor, catalog,
               image_size: tuple[int, int]) -> np.ndarray:
    """Normalised keypoints (M, 32, 2) of objects of class indices labels (M,) with true rotations
    (M, 3, 3), seen through K (3, 3) -> (M,) error modulo half turns of PnP on them (the node's
    pose_source pnp; `keypoint_probe.pnp_errors`)."""
    sizes = np.array([catalog[label + 1].size_m for label in labels.tolist()]).reshape(-1, 3)
    cameras = np.broadcast_to(K.double().numpy(), (len(kp), 3, 3))
    return keypoint_probe.pnp_errors(denormalise_points(kp, image_size), sizes, cameras, R_gt)


def roi_rows(model, image: torch.Tensor, target: dict) -> np.ndarray:
    """The RoI head at every true box of one frame, image (3, H, W), its target dict -> per object (G, 3):
    rotation error (deg), the same modulo half turns (its rotation turned by its most likely half turn),
    IoU of its refined box with the true one."""
    read = model.read_roi(image[None], [target["boxes"]])
    R = turned_rotations({"pred_R": read["R"], "pred_half_turn": read["half_turn"]})  # (G, 3, 3)
    R_gt = target["R"].double().numpy()
    iou = paired_box_iou(read["boxes"], target["boxes"]).double().numpy()
    modulo = rotation_error_modulo_half_turns_deg(R, R_gt)
    return np.stack([rotation_error_deg(R, R_gt), modulo, iou], axis=-1)


def reader_rows(model, image: torch.Tensor, target: dict, catalog, image_size: tuple[int, int]) -> np.ndarray:
    """The keypoint reader at every true box of one frame, image (3, H, W), its target dict -> per
    object (G, 3): keypoint error px, spread ratio, PnP rotation error modulo half turns (deg)."""
    scale = np.array(image_size, dtype=np.float64)
    kp = model.read_keypoints(image[None], [target["boxes"]]).double().numpy()  # (G, 32, 2) normalised
    kp_gt = target["keypoints"].double().numpy()
    R_gt = target["R"].double().numpy()
    rotation = pnp_errors(kp, target["labels"], R_gt, target["K"], catalog, image_size)
    return np.stack([np.linalg.norm((kp - kp_gt) * scale, axis=-1).mean(-1),
                     keypoint_spread(kp * scale) / keypoint_spread(kp_gt * scale), rotation], axis=-1)


@torch.no_grad()
def query_errors(path: str, sequences: list, stride: int) -> dict:
    """The errors of one checkpoint's matched queries over the windows of `sequences`."""
    model, cfg, _ = load_checkpoint(path)
    model = model.float().eval()
    w, h = cfg.image_size
    catalog = load_catalog()
    data = WindowDataset(sequences, window=cfg.window, stride=stride, image_size=cfg.image_size,
                         catalog=catalog, min_visib=PAPER_MIN_VISIB)
    matcher, errors, rows, rotations, rotations_gt = HungarianMatcher(), [], [], [], []
    read, roi_read = [], []
    for i in range(len(data)):
        images, targets = data[i]
        K = torch.stack([t["K"] for t in targets])[None]  # (1, T, 3, 3)
        out = model(images[None], K, aux=False)
        target = targets[-1]
        ((src, tgt),) = matcher(out, [target])
        errors.append(class_error(out["pred_logits"][0, src], target["labels"][tgt]).item())
        scale = np.array([w, h], dtype=np.float64)
        kp_normalised = out["pred_keypoints"][0, src].double().numpy()  # (M, 32, 2)
        kp = kp_normalised * scale  # (M, 32, 2) pixels
        kp_gt = target["keypoints"][tgt].double().numpy() * scale
        R, R_gt = turned_rotations(out)[0, src.numpy()], target["R"][tgt].double().numpy()
        t, t_gt = out["pred_t"][0, src].double().numpy(), target["t"][tgt].double().numpy()
        modulo = rotation_error_modulo_half_turns_deg(R, R_gt)
        iou = paired_box_iou(out["pred_boxes"][0, src], target["boxes"][tgt]).double().numpy()
        pnp = pnp_errors(kp_normalised, target["labels"][tgt], R_gt, target["K"], catalog, cfg.image_size)
        rows.append(np.stack([np.linalg.norm(kp - kp_gt, axis=-1).mean(-1),
                              keypoint_spread(kp) / keypoint_spread(kp_gt),
                              rotation_error_deg(R, R_gt), modulo, np.linalg.norm(t - t_gt, axis=-1) * 100.0,
                              iou, pnp], axis=-1))
        rotations.append(R)
        rotations_gt.append(R_gt)
        if model.keypoint_reader is not None and len(target["labels"]):
            read.append(reader_rows(model, images[-1], target, catalog, cfg.image_size))
        if model.roi_head is not None and len(target["labels"]):
            roi_read.append(roi_rows(model, images[-1], target))
    a = np.median(np.concatenate(rows), axis=0)
    reader = {}
    if read:
        r = np.concatenate(read)
        reader = {"reader_at_true_boxes": {"objects": len(r), "keypoint_px": float(np.median(r[:, 0])),
                                           "keypoint_spread_ratio": float(np.median(r[:, 1])),
                                           "pnp_rotation_deg_modulo_half_turns": float(np.median(r[:, 2])),
                                           "pnp_under_30deg": float(np.mean(r[:, 2] < 30.0))}}
    if roi_read:
        r = np.concatenate(roi_read)
        reader["roi_head_at_true_boxes"] = {"objects": len(r), **rotation_summary(r[:, 0], r[:, 1]),
                                            "refined_box_iou": float(np.median(r[:, 2]))}
    return {**reader, "checkpoint": path, "windows": len(data), "class_error": float(np.mean(errors)),
            "keypoint_px": float(a[0]), "keypoint_spread_ratio": float(a[1]), "rotation_deg": float(a[2]),
            "rotation_deg_modulo_half_turns": float(a[3]), "translation_cm": float(a[4]),
            "box_iou": float(a[5]), "pnp_rotation_deg_modulo_half_turns": float(a[6]),
            "rotation_spread_deg": rotation_spread_deg(np.concatenate(rotations)),
            "rotation_spread_gt_deg": rotation_spread_deg(np.concatenate(rotations_gt))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--data", required=True, help="a split folder (or one sequence)")
    parser.add_argument("--sequences", type=int, default=6, help="the first N sequences")
    parser.add_argument("--stride", type=int, default=8, help="every N-th window start")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    catalog = load_catalog()
    sequences = [read_sequence(p, catalog=catalog) for p in find_sequences(args.data)[:args.sequences]]
    rows = [query_errors(c, sequences, args.stride) for c in args.checkpoints]
    for r in rows:
        print(f"{r['checkpoint']}: class_error {r['class_error']:.1f} %, keypoints {r['keypoint_px']:.1f} px "
              f"(spread x{r['keypoint_spread_ratio']:.2f}), rotation {r['rotation_deg']:.0f} deg "
              f"({r['rotation_deg_modulo_half_turns']:.0f} modulo half turns; spread "
              f"{r['rotation_spread_deg']:.0f}, ground truth {r['rotation_spread_gt_deg']:.0f}), "
              f"PnP on the keypoints {r['pnp_rotation_deg_modulo_half_turns']:.0f} modulo half turns, "
              f"translation {r['translation_cm']:.1f} cm, box IoU {r['box_iou']:.2f}, "
              f"over {r['windows']} windows")
        if "reader_at_true_boxes" in r:
            q = r["reader_at_true_boxes"]
            print(f"  the reader at the true boxes ({q['objects']} objects): keypoints "
                  f"{q['keypoint_px']:.1f} px (spread x{q['keypoint_spread_ratio']:.2f}), PnP rotation "
                  f"{q['pnp_rotation_deg_modulo_half_turns']:.0f} deg modulo half turns, "
                  f"{100 * q['pnp_under_30deg']:.0f} % under 30 deg")
        if "roi_head_at_true_boxes" in r:
            q = r["roi_head_at_true_boxes"]
            print(f"  the RoI head at the true boxes ({q['objects']} objects): rotation "
                  f"{q['rotation_deg']:.0f} deg "
                  f"({q['rotation_deg_modulo_half_turns']:.0f} modulo half turns, "
                  f"{100 * q['rotation_under_30_deg']:.0f} % under 30; half turn right "
                  f"{100 * q['half_turn_right']:.0f} %), refined box IoU {q['refined_box_iou']:.2f}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"data": args.data, "sequences": [str(s.path) for s in sequences],
                                        "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
