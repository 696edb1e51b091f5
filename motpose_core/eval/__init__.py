"""Evaluation: pose metrics (ADD, ADD-S, VOCap AUC), matching, cardinality error, COCO box AP, BOP CSV.

Metric code is pure numpy / scipy / pycocotools and independent of the model. The command modules
(`command`: `motpose evaluate`, `ablation`: `motpose ablation`) are imported only when run.
"""

from motpose_core.eval.cardinality import CardinalityAccumulator, frame_set_errors
from motpose_core.eval.coco import CocoAccumulator
from motpose_core.eval.evaluator import evaluate_predictions, frame_key
from motpose_core.eval.matching import box_iou, greedy_match, match_frame
from motpose_core.eval.metrics import accuracy_curve, add, add_s_or_add, adds, vocap_auc
from motpose_core.eval.prediction import Prediction
from motpose_core.eval.results_csv import ResultsCSVError, read_results_csv, write_results_csv

__all__ = [
    "CardinalityAccumulator",
    "CocoAccumulator",
    "Prediction",
    "ResultsCSVError",
    "accuracy_curve",
    "add",
    "add_s_or_add",
    "adds",
    "box_iou",
    "evaluate_predictions",
    "frame_key",
    "frame_set_errors",
    "greedy_match",
    "match_frame",
    "read_results_csv",
    "vocap_auc",
    "write_results_csv",
]
