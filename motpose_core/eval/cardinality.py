"""Cardinality error (CE) and false-negative rate (FN) as the paper defines them (Tables II, III).

Per frame, with Y the multiset of ground-truth object ids and Y' the predicted one:
    CE = |(Y - Y') + (Y' - Y)| / |Y|        FN = |Y - Y'| / |Y|    (multiset differences)
Aggregation per split (our choice, the paper does not say): CE is the mean of the per-frame values
over the frames with at least one ground-truth object (a frame without any has an undefined CE; its
predictions are counted as `false_positives_empty`); FN is pooled, missed instances over all
ground-truth instances of the split. The "all" entry aggregates every frame of every split the
same way.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass


def frame_set_errors(pred_ids: Iterable[int], gt_ids: Iterable[int]) -> tuple[int, int, int]:
    """(|symmetric difference|, |Y - Y'| missed, |Y|) of one frame's id multisets."""
    pred = Counter(int(i) for i in pred_ids)
    gt = Counter(int(i) for i in gt_ids)
    missed = sum((gt - pred).values())
    extra = sum((pred - gt).values())
    return missed + extra, missed, sum(gt.values())


@dataclass
class _SplitTotals:
    frames: int = 0
    frames_scored: int = 0
    ce_sum: float = 0.0
    gt_instances: int = 0
    missed: int = 0
    sym_diff: int = 0
    false_positives_empty: int = 0

    def add(self, sym_diff: int, missed: int, n_gt: int, n_pred: int) -> None:
        self.frames += 1
        if n_gt == 0:
            self.false_positives_empty += n_pred
            return
        self.frames_scored += 1
        self.ce_sum += sym_diff / n_gt
        self.gt_instances += n_gt
        self.missed += missed
        self.sym_diff += sym_diff

    def summary(self) -> dict:
        return {
            "ce": self.ce_sum / self.frames_scored if self.frames_scored else None,
            "fn": self.missed / self.gt_instances if self.gt_instances else None,
            "frames": self.frames,
            "frames_scored": self.frames_scored,
            "gt_instances": self.gt_instances,
            "missed": self.missed,
            "sym_diff": self.sym_diff,
            "false_positives_empty": self.false_positives_empty,
        }


class CardinalityAccumulator:
    """Collects per-frame set errors by split; `summary()` gives CE and FN per split and for all."""

    def __init__(self) -> None:
        self._splits: dict[str, _SplitTotals] = {}
        self._all = _SplitTotals()

    def add_frame(self, split: str, pred_ids: Iterable[int], gt_ids: Iterable[int]) -> None:
        pred_ids = list(pred_ids)
        sym_diff, missed, n_gt = frame_set_errors(pred_ids, gt_ids)
        self._splits.setdefault(split, _SplitTotals()).add(sym_diff, missed, n_gt, len(pred_ids))
        self._all.add(sym_diff, missed, n_gt, len(pred_ids))

    def summary(self) -> dict[str, dict]:
        out = {split: totals.summary() for split, totals in sorted(self._splits.items())}
        out["all"] = self._all.summary()
        return out
