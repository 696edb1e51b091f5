"""bf16 against fp32 inference of one checkpoint on bags: do the detections and keypoints agree?

Every image of each bag is streamed (as `motpose replay` does, the temporal buffer reset per bag)
through two StreamingPredictors of the same weights, one at fp32 and one at bf16. Per frame the
detections above the score threshold (default: the node's 0.5) "agree" when both precisions report
the same queries with the same classes; for those queries the mean keypoint distance (pixels of
the bag's image) is recorded. Goals (issue: bf16 on this CPU's AMX units): agreement on >= 95 % of
frames, keypoints within 1 px on average. Writes the JSON summary given by --out.

    .venv/bin/python tools/research/precision_parity.py --out benchmarks/precision_parity.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

SAMPLE_BAGS = ("pick_targeted", "pick_untargeted", "move")
NODE_THRESHOLD = 0.5


def bag_inputs(bag: Path, cfg, extra) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb, K at the image's size) of every image of `bag`, in log order."""
    from motpose_ros.offline.bag.frames import model_inputs
    from motpose_ros.runtime.pipeline import fallback_camera

    return model_inputs(bag, fallback_camera(cfg, extra))


def compare_bag(bag: Path, checkpoint: Path, threshold: float) -> dict:
    from motpose_core.catalog import load_catalog
    from motpose_core.checkpoint import load_checkpoint
    from motpose_core.model.streaming import StreamingPredictor

    model, cfg, extra = load_checkpoint(checkpoint)
    catalog = load_catalog()
    predictors = {p: StreamingPredictor(model, catalog, score_threshold=threshold, precision=p)
                  for p in ("fp32", "bf16")}
    agree, frames, kp_px, score_diff = 0, 0, [], []
    for rgb, K in bag_inputs(bag, cfg, extra):
        a, b = (predictors[p].step(rgb, K) for p in ("fp32", "bf16"))
        same = sorted((d.query, d.obj_id) for d in a) == sorted((d.query, d.obj_id) for d in b)
        agree += same
        frames += 1
        by_query = {d.query: d for d in b}
        for d in a:
            if d.query in by_query:
                other = by_query[d.query]
                kp_px.append(float(np.linalg.norm(d.keypoints - other.keypoints, axis=-1).mean()))
                score_diff.append(abs(d.score - other.score))
    return {"bag": str(bag.relative_to(REPO) if bag.is_relative_to(REPO) else bag), "frames": frames,
            "frames_same_detections": agree, "fraction_same_detections": round(agree / max(frames, 1), 4),
            "detections_compared": len(kp_px),
            "keypoint_px_mean": round(statistics.fmean(kp_px), 4) if kp_px else None,
            "keypoint_px_max": round(max(kp_px), 4) if kp_px else None,
            "score_abs_diff_max": round(max(score_diff), 5) if score_diff else None}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=REPO / "models" / "motpose_lite.pt")
    parser.add_argument("--bags", type=Path, nargs="+", default=[REPO / "bags" / b for b in SAMPLE_BAGS])
    parser.add_argument("--score-threshold", type=float, default=NODE_THRESHOLD)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "precision_parity.json")
    args = parser.parse_args(argv)
    import torch

    from motpose_core.precision import cpu_has_bf16
    from motpose_ros.offline.bench import cpu_model

    bags = [compare_bag(b, args.checkpoint, args.score_threshold) for b in args.bags]
    frames = sum(b["frames"] for b in bags)
    same = sum(b["frames_same_detections"] for b in bags)
    weighted = [(b["keypoint_px_mean"], b["detections_compared"]) for b in bags if b["detections_compared"]]
    kp_mean = sum(m * n for m, n in weighted) / sum(n for _, n in weighted) if weighted else None
    command = "python tools/research/precision_parity.py " + " ".join(sys.argv[1:] if argv is None else argv)
    report = {"command": command,
              "checkpoint": str(args.checkpoint), "score_threshold": args.score_threshold,
              "cpu": cpu_model(), "cpu_bf16_units": cpu_has_bf16(),
              "torch": torch.__version__, "bags": bags, "frames": frames,
              "fraction_same_detections": round(same / max(frames, 1), 4),
              "keypoint_px_mean": round(kp_mean, 4) if kp_mean is not None else None,
              "goals": {"fraction_same_detections_min": 0.95, "keypoint_px_mean_max": 1.0}}
    report["goals"]["met"] = bool(report["fraction_same_detections"] >= 0.95
                                  and kp_mean is not None and kp_mean <= 1.0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: v for k, v in report.items() if k != "bags"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
