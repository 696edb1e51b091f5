"""Where the time goes: torch.profiler over lite training steps and single-frame inference passes.

Training: `StepRunner` steps of config/synpick_lite.yaml's model, loss and optimiser on synthetic
windows (as `motpose bench`'s training entry; data loading excluded). Inference: the shipped model's
`StreamingPredictor.step` on a 640x480 frame (preprocessing, model, post-processing). Both at
`--precision`. Writes the top operators by self CPU time, with their share, to --out.

    OMP_NUM_THREADS=2 .venv/bin/python tools/research/profile_step.py --out benchmarks/profile.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def top_ops(prof, count: int) -> dict:
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    return {"self_cpu_ms_total": round(total / 1e3, 2),
            "top": [{"op": e.key, "calls": e.count, "self_cpu_ms": round(e.self_cpu_time_total / 1e3, 2),
                     "share": round(e.self_cpu_time_total / total, 4)} for e in events[:count]]}


def profile_training(precision: str, steps: int, count: int) -> dict:
    from motpose_core.bench.training import _runner, synthetic_batch
    from motpose_core.catalog import load_catalog
    from motpose_core.train.config import load_train_config
    from motpose_core.train.engine import prepare_batch

    cfg = load_train_config(REPO / "config" / "synpick_lite.yaml")
    catalog = load_catalog()
    device = torch.device("cpu")
    runner = _runner(cfg, precision, catalog, device, steps + 2)
    batch = prepare_batch(synthetic_batch(cfg, catalog, 8, cfg.seed), device)
    runner(*batch)  # warm-up
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            runner(*batch)
    return {"steps": steps, "step_s": round((time.perf_counter() - t0) / steps, 3),
            "batch_windows": cfg.optim.batch_size, "window": cfg.window, **top_ops(prof, count)}


def profile_inference(precision: str, frames: int, count: int) -> dict:
    from motpose_core.catalog import load_catalog
    from motpose_core.checkpoint import load_checkpoint
    from motpose_core.model.streaming import StreamingPredictor

    model, _, _ = load_checkpoint(REPO / "models" / "motpose_lite.pt")
    predictor = StreamingPredictor(model, load_catalog(), score_threshold=0.05, window=1, precision=precision)
    image = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    K = np.array([[1066.8, 0.0, 319.5], [0.0, 1067.5, 239.5], [0.0, 0.0, 1.0]])
    for _ in range(3):
        predictor.step(image, K)
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(frames):
            predictor.step(image, K)
    return {"frames": frames, "ms_per_frame": round((time.perf_counter() - t0) / frames * 1e3, 2),
            "image": [640, 480], **top_ops(prof, count)}


def main(argv: list[str] | None = None) -> int:
    from motpose_core.precision import PRECISIONS, autocast_dtype, precision_name

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--precision", default="auto", choices=PRECISIONS)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--top", type=int, default=12)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "profile.json")
    args = parser.parse_args(argv)
    given = sys.argv[1:] if argv is None else argv
    report = {"command": "python tools/research/profile_step.py " + " ".join(given),
              "torch_threads": torch.get_num_threads(), "precision": args.precision,
              "precision_used": precision_name(autocast_dtype(args.precision, "cpu")),
              "training": profile_training(args.precision, args.steps, args.top),
              "inference": profile_inference(args.precision, args.frames, args.top)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for part in ("training", "inference"):
        print(part, ", ".join(f"{o['op']} {o['share']:.0%}" for o in report[part]["top"][:8]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
