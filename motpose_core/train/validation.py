"""Pose validation during training: the validation sequences streamed through the model as it is
deployed (StreamingPredictor, frame by frame), scored with the evaluation metrics.

`pose_validator(...)` returns the `validate_fn(model, cfg, epoch) -> dict` hook of the training
engine. Its keys can be watched by early stopping (`optim.monitor`): `val_adds_auc` (ADD-S AUC) and
`val_add_or_adds_auc` (ADD(-S) AUC: ADD-S for symmetric objects, ADD for the rest), both means over
objects in 0..100, `val_ce`, `val_fn` (all splits) and `val_ap` (COCO box AP). The pose and set
metrics count the detections scoring at least `data.val_score_threshold`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from motpose_core.catalog import ObjectCatalog
from motpose_core.data.types import Sequence as DataSequence
from motpose_core.eval.evaluator import evaluate_predictions
from motpose_core.eval.inference import run_model
from motpose_core.model.motpose import MOTPose
from motpose_core.model.streaming import StreamingPredictor

POSE_METRICS = ("val_add_or_adds_auc", "val_adds_auc", "val_ce", "val_fn", "val_ap")
DETECT_THRESHOLD = 0.05  # COCO AP sees low-score detections; pose and set metrics use score_threshold


def _value(x: float | None) -> float:
    return float("nan") if x is None else float(x)


def pose_summary(result: dict) -> dict[str, float]:
    """The POSE_METRICS of an `evaluate_predictions` result (NaN where undefined)."""
    mean, sets = result["pose"]["mean"], result["cardinality"]["all"]
    return {"val_add_or_adds_auc": _value(mean["add_or_adds"]), "val_adds_auc": _value(mean["adds"]),
            "val_ce": _value(sets["ce"]), "val_fn": _value(sets["fn"]),
            "val_ap": _value(result["coco"]["AP"])}


def pose_validator(sequences: Sequence[DataSequence], catalog: ObjectCatalog,
                   score_threshold: float) -> Callable[[MOTPose, object, int], dict[str, float]]:
    """A validate_fn scoring `sequences` (first T-1 frames of each skipped, as the paper does)."""
    if not sequences:
        raise ValueError("pose validation needs at least one validation sequence")

    @torch.no_grad()
    def validate(model: MOTPose, cfg, epoch: int) -> dict[str, float]:
        device = next(model.parameters()).device
        predictor = StreamingPredictor(model, catalog, device=device, score_threshold=DETECT_THRESHOLD,
                                       precision=cfg.optim.precision)
        predictions = run_model(predictor, sequences, informed=False, progress=False)
        result = evaluate_predictions(sequences, predictions, catalog, skip_first=predictor.window - 1,
                                      score_threshold=score_threshold)
        model.train()
        return pose_summary(result)

    return validate
