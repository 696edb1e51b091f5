"""Which half turns does a checkpoint's RoI head get wrong: in-plane or face flips, for boxes and
cylinders?

At every true box of a folder's frames (every `--stride`-th), the head's half-turn logits
(`MOTPose.read_roi`) are compared with the half turn that takes its rotation read nearest the truth
(`criterion.nearest_half_turn`). A wrong one differs from the right one by a half turn about one model
axis: "in-plane" when that axis is the one nearest the line of sight in the object's frame (only the
orientation of the face's glyph tells them apart), "flip" otherwise (it turns another face to the
camera). Counts per proxy shape (`ObjectInfo.proxy_shape`), printed as JSON.

    .venv/bin/python tools/research/half_turn_errors.py runs/x/best_roi.pt --data data/test/test_pick3 \\
        --stride 3
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import torch

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.data.dataset import PAPER_MIN_VISIB
from motpose_core.model.criterion import nearest_half_turn
from motpose_core.train.roi_stage import split_dataset

KINDS = ("right", "in_plane", "flip")


def error_kind(right: int, read: int, view: torch.Tensor) -> str:
    """The kind of a half-turn read `read` where `right` is right (indices into `HALF_TURNS`, 0 the
    identity, k the half turn about model axis k - 1), for a line of sight `view` (3,) in the object's
    frame."""
    if right == read:
        return "right"
    axis = ({1, 2, 3} - {right, read}).pop() if right and read else right or read  # their product's axis
    return "in_plane" if axis == int(view.abs().argmax()) + 1 else "flip"


@torch.no_grad()
def half_turn_errors(checkpoint: str, folder: str, stride: int) -> dict[str, dict[str, float]]:
    """Per proxy shape: the fraction of each kind (`KINDS`) and the number of objects."""
    model = load_checkpoint(checkpoint)[0].float().eval()
    catalog = load_catalog()
    data = split_dataset([folder], model, catalog, stride, PAPER_MIN_VISIB)
    counts: dict[str, Counter] = {}
    for i in range(len(data)):
        images, (target,) = data[i]
        if len(target["labels"]) == 0:
            continue
        read = model.read_roi(images, [target["boxes"]])
        right = nearest_half_turn(read["R"].double(), target["R"].double())
        views = torch.einsum("mji,mj->mi", target["R"].double(), target["t"].double())  # object frame
        for k, obj_id in enumerate(target["obj_ids"].tolist()):
            kind = error_kind(int(right[k]), int(read["half_turn"][k].argmax()), views[k])
            counts.setdefault(catalog[obj_id].proxy_shape, Counter())[kind] += 1
    return {shape: {**{kind: c[kind] / sum(c.values()) for kind in KINDS}, "objects": sum(c.values())}
            for shape, c in sorted(counts.items())}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a checkpoint with the RoI head (model.roi_head)")
    parser.add_argument("--data", required=True, help="a split (or sequence) folder")
    parser.add_argument("--stride", type=int, default=1, help="every N-th frame")
    args = parser.parse_args(argv)
    print(json.dumps(half_turn_errors(args.checkpoint, args.data, args.stride), indent=2))


if __name__ == "__main__":
    main()
