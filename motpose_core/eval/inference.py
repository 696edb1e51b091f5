"""Running a model over sequences for evaluation: every sequence streamed frame by frame through a
StreamingPredictor, as deployed, its detections collected per frame key. Used by `motpose evaluate`,
training validation and the threshold selection tool."""

from __future__ import annotations

import time
from collections.abc import Sequence as Seq
from typing import Any

from tqdm import tqdm

from motpose_core.data.reader import load_image
from motpose_core.data.types import Sequence
from motpose_core.eval.evaluator import FrameKey, frame_key
from motpose_core.eval.informed import known_objects
from motpose_core.eval.prediction import Prediction


def run_model(predictor: Any, sequences: Seq[Sequence], informed: bool,
              progress: bool) -> dict[FrameKey, list[Prediction]]:
    """Stream every sequence through the predictor (reset per sequence) and collect its detections."""
    out: dict[FrameKey, list[Prediction]] = {}
    total = sum(len(s.frames) for s in sequences)
    label = "model (informed)" if informed else "model"
    with tqdm(total=total, desc=label, unit="frame", disable=not progress) as bar:
        for seq in sequences:
            predictor.reset()
            predictor.set_known_objects(sorted(known_objects(seq).elements()) if informed else None)
            for frame in seq.frames:
                image = load_image(frame)
                start = time.perf_counter()
                detections = predictor.step(image, frame.K)
                elapsed = time.perf_counter() - start
                out[frame_key(seq, frame)] = [Prediction.from_detection(d, time=elapsed) for d in detections]
                bar.update(1)
    return out
