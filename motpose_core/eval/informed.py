"""Informed detection (the paper's bin-picking scenario): the objects in the bin are known a priori.

`known_objects(sequence)` is a sequence's true object list (each id as often as it appears at once
in one frame; `frames_known_objects` the same from per-frame id lists). The model applies it inside
the node (`apply_known_objects` / `StreamingPredictor.set_known_objects`); for stored results
without class scores, `filter_known` applies the same limits to finished detections.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from collections.abc import Sequence as Seq
from typing import TypeVar

from motpose_core.data.types import Sequence

P = TypeVar("P")


def frames_known_objects(frames: Iterable[Iterable[int]]) -> Counter:
    """Counter obj_id -> the largest number of instances of it in any one frame's id list."""
    known: Counter = Counter()
    for ids in frames:
        known |= Counter(int(i) for i in ids)
    return known


def known_objects(sequence: Sequence) -> Counter:
    """Counter obj_id -> the largest number of instances of it in any one frame (all visibilities)."""
    return frames_known_objects((o.obj_id for o in frame.objects) for frame in sequence.frames)


def filter_known(predictions: Seq[P], known: Counter) -> list[P]:
    """Keep the highest-scored detections of listed classes, at most the listed count per class."""
    kept: list[P] = []
    used: Counter = Counter()
    for p in sorted(predictions, key=lambda p: -float(p.score)):
        obj_id = int(p.obj_id)
        if used[obj_id] < known.get(obj_id, 0):
            used[obj_id] += 1
            kept.append(p)
    return kept
