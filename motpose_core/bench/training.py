"""Training throughput: frames per second through forward, loss, backward and the AdamW step.

`measure_training(cfg, steps)` times `steps` optimiser steps on synthetic windows of the configured
size (random images; targets from random poses of catalogue objects, projected with a plausible K),
so it measures the model and loss, not data loading; with several `precisions` their steps
alternate. `motpose bench` calls it;
`python -m motpose_core.bench.training --config config/synpick_lite.yaml --out benchmarks/train_speed.json`
writes the committed numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np
import torch

from motpose_core import geometry
from motpose_core.bench.timing import timed
from motpose_core.catalog import ObjectCatalog, load_catalog
from motpose_core.device import resolve_device
from motpose_core.model.motpose import MOTPose
from motpose_core.precision import PRECISIONS, precision_name
from motpose_core.train.config import TrainConfig, load_train_config
from motpose_core.train.engine import StepRunner, build_criterion, build_optimizer, build_scheduler


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def synthetic_frame_target(catalog: ObjectCatalog, image_size: tuple[int, int], K: np.ndarray, count: int,
                           rng: np.random.Generator, depth: float) -> dict[str, torch.Tensor]:
    """One frame's target dict (collate_windows layout) for `count` random objects in view."""
    w, h = image_size
    labels, boxes, kps, Rs, ts = [], [], [], [], []
    for _ in range(count):
        obj_id = int(rng.integers(1, catalog.num_classes + 1))
        R = _random_rotation(rng)
        u, v = rng.uniform(0.25, 0.75) * w, rng.uniform(0.25, 0.75) * h
        t = geometry.backproject(u, v, depth * rng.uniform(0.9, 1.1), K)
        uv = geometry.project_model(geometry.ibb_keypoints(catalog[obj_id].size_m), R, t, K)
        kp = (uv + 0.5) / np.array([w, h])  # normalised as motpose_core.data.dataset
        lo, hi = kp.min(0).clip(0, 1), kp.max(0).clip(0, 1)
        labels.append(obj_id - 1)
        boxes.append(np.concatenate([(lo + hi) / 2, hi - lo]))
        kps.append(kp)
        Rs.append(R)
        ts.append(t)
    as_f = lambda x: torch.tensor(np.array(x), dtype=torch.float32)  # noqa: E731
    return {"labels": torch.tensor(labels, dtype=torch.int64), "boxes": as_f(boxes), "keypoints": as_f(kps),
            "R": as_f(Rs), "t": as_f(ts), "K": torch.tensor(K, dtype=torch.float32)}


def synthetic_batch(cfg: TrainConfig, catalog: ObjectCatalog, objects: int, seed: int = 0):
    """(images (B, T, 3, H, W), targets B x T dicts) shaped like `collate_windows` output."""
    rng = np.random.default_rng(seed)
    w, h = cfg.image_size
    K = geometry.centred_pinhole(cfg.model.f_train, (w, h))
    b, t = cfg.optim.batch_size, cfg.window
    images = torch.rand(b, t, 3, h, w, generator=torch.Generator().manual_seed(seed))
    depth = cfg.model.depth_prior
    targets = [[synthetic_frame_target(catalog, (w, h), K, objects, rng, depth) for _ in range(t)]
               for _ in range(b)]
    return images, targets


def _runner(cfg: TrainConfig, precision: str, catalog: ObjectCatalog, device: torch.device,
            steps: int) -> StepRunner:
    """A fresh model, criterion and optimiser at `precision`, from the config's seed."""
    cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, precision=precision))
    torch.manual_seed(cfg.seed)
    model = MOTPose(cfg.model).to(device)
    criterion = build_criterion(cfg, catalog).to(device)
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, max(1, steps), cfg)
    return StepRunner(model, criterion, optimizer, scheduler, device, cfg)


def measure_training(cfg: TrainConfig, steps: int = 10, warmup: int = 2, objects: int = 8,
                     precisions: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Time `steps` training steps (after `warmup` untimed ones) of `cfg`'s model, batch and device at
    each of `precisions` (default: the config's); the precisions' steps alternate, so they see the
    same machine load. Top-level rates are those of the first precision; `runs` has each one's."""
    from motpose_core.train.engine import prepare_batch

    device = resolve_device(cfg.device)
    catalog = load_catalog(cfg.data.catalog, cfg.data.models_dir)
    precisions = precisions or (cfg.optim.precision,)
    runners = {p: _runner(cfg, p, catalog, device, steps) for p in precisions}
    batch = prepare_batch(synthetic_batch(cfg, catalog, objects, cfg.seed), device)
    seconds = {p: 0.0 for p in precisions}
    for i in range(warmup + steps):
        for p in precisions if i % 2 == 0 else precisions[::-1]:
            elapsed = timed(lambda p=p: runners[p](*batch), device)
            if i >= warmup:
                seconds[p] += elapsed
    frames = steps * cfg.optim.batch_size * cfg.window
    runs = {p: {"precision_used": precision_name(runners[p].dtype), "seconds": round(seconds[p], 3),
                "step_s": round(seconds[p] / steps, 4), "frames_per_s": round(frames / seconds[p], 3),
                "windows_per_s": round(steps * cfg.optim.batch_size / seconds[p], 3)} for p in precisions}
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {
        "config": cfg.source,
        "device": str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
        "cpu": platform.processor() or platform.machine(),
        "torch_threads": torch.get_num_threads(), "load_average_1min": load,
        "backbone": cfg.model.backbone, "d_model": cfg.model.d_model,
        "layers": [cfg.model.enc_layers, cfg.model.dec_layers], "num_queries": cfg.model.num_queries,
        "image_size": list(cfg.image_size), "window": cfg.window, "batch_windows": cfg.optim.batch_size,
        "objects_per_frame": objects, "steps": steps, "precision": precisions[0], **runs[precisions[0]],
        "runs": runs,
        "what": "forward + loss + backward + AdamW step on synthetic windows; data loading excluded",
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="measure MOTPose training throughput (frames/s)")
    parser.add_argument("--config", action="append", required=True, help="training YAML (repeatable)")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--device", help="overrides the config's device")
    parser.add_argument("--precision", nargs="+", choices=PRECISIONS, default=None,
                        help="precisions to time, alternating (default: the config's optim.precision)")
    parser.add_argument("--out", default="benchmarks/train_speed.json")
    args = parser.parse_args(argv)
    results = []
    for path in args.config:
        cfg = load_train_config(path)
        if args.device:
            cfg.device = args.device
        results.append(measure_training(cfg, args.steps, precisions=args.precision and tuple(args.precision)))
        print(json.dumps(results[-1]))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = "python -m motpose_core.bench.training " + " ".join(f"--config {c}" for c in args.config)
    if args.precision:
        cmd += " --precision " + " ".join(args.precision)
    report = {"command": f"{cmd} --steps {args.steps}", "results": results}
    out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
