"""Speed benchmark: single-frame inference vs fused streaming inference on the same model.

Not a test. `measure_streaming(cfg, frames, device)` builds a randomly initialised model (speed
does not depend on the weights) and times, frame by frame and interleaved (both see the same
machine load; the order alternates per frame), (a) the single-frame path (preprocess, backbone,
transformer, heads, no fusion) and (b) `StreamingPredictor.step_raw` with the full window cache
(preprocess, the same single-frame pass, TEFM / TOFM over T-1 cached frames, caching).
Goal: fused <= 1.05x single-frame. `measure_precisions` times the single-frame pass at several
compute precisions (fp32 / bf16 / auto) the same way.

    python -m motpose_core.bench.inference --config config/synpick_lite.yaml --out benchmarks/model_speed.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from motpose_core.bench.timing import device_name, timed
from motpose_core.catalog import ObjectCatalog, ObjectInfo
from motpose_core.device import resolve_device
from motpose_core.geometry import centred_pinhole
from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose
from motpose_core.model.streaming import StreamingPredictor
from motpose_core.precision import PRECISIONS
from motpose_core.yamlfile import read_config_yaml

# The lite model used when no config file is given (ResNet-18, small transformer, 320x240).
LITE_FALLBACK = dict(backbone="resnet18", d_model=128, nheads=8, enc_layers=3, dec_layers=3,
                     dim_feedforward=1024, num_queries=30, image_size=(320, 240), window=8,
                     f_train=907.4, depth_prior=1.9)  # the SynPick camera at 320x240


def _dummy_catalog(num_classes: int) -> ObjectCatalog:
    return ObjectCatalog([ObjectInfo(i, f"obj_{i:06d}", 100.0, (50.0, 50.0, 50.0), False)
                          for i in range(1, num_classes + 1)])


def _bench_model(cfg: ModelConfig, device: torch.device) -> tuple[MOTPose, ObjectCatalog, np.ndarray]:
    """A randomly initialised model of `cfg` in eval mode (speed does not depend on the weights), a
    catalogue of its classes and the training camera's K at the model's input size."""
    cfg = dataclasses.replace(cfg, pretrained=None)
    torch.manual_seed(0)
    model = MOTPose(cfg).to(device).eval()
    return model, _dummy_catalog(cfg.num_classes), centred_pinhole(cfg.f_train, cfg.image_size)


def _alternating_ms(runs: dict[str, Callable[[np.ndarray], object]], images: list[np.ndarray], frames: int,
                    warmup: int, device: torch.device) -> dict[str, list[float]]:
    """Milliseconds of each run per frame, the runs alternating in order (reversed every other
    frame) so that all see the same machine load; the first `warmup` frames are not timed."""
    times: dict[str, list[float]] = {name: [] for name in runs}
    order = list(runs)
    with torch.inference_mode():
        for i in range(warmup + frames):
            image = images[i % len(images)]
            for name in order if i % 2 == 0 else order[::-1]:
                seconds = timed(lambda name=name, image=image: runs[name](image), device)
                if i >= warmup:
                    times[name].append(seconds * 1e3)
    return times


def measure_streaming(cfg: ModelConfig, frames: int = 40, device: str | torch.device = "cpu",
                      warmup: int | None = None, precision: str = "auto") -> dict:
    """Time single-frame vs fused streaming inference for `frames` frames; a JSON-ready dict."""
    device = resolve_device(device)
    model, catalog, K = _bench_model(cfg, device)
    cfg = model.cfg
    predictor = StreamingPredictor(model, catalog, device=device, precision=precision)
    single_frame = StreamingPredictor(model, catalog, device=device, window=1, precision=precision)
    w, h = cfg.image_size
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(8)]
    warmup = cfg.window if warmup is None else warmup  # fills the cache before timing
    runs = {"single": lambda image: single_frame.step_raw(image, K),
            "fused": lambda image: predictor.step_raw(image, K)}
    times = _alternating_ms(runs, images, frames, warmup, device)
    single_ms, fused_ms = times["single"], times["fused"]
    single, fused = statistics.median(single_ms), statistics.median(fused_ms)
    paired = statistics.median(f / s for f, s in zip(fused_ms, single_ms, strict=True))
    return {
        "model": cfg.to_dict(),
        "device": str(device),
        "device_name": device_name(device),
        "precision": precision,
        "precision_used": predictor.precision,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "frames": frames,
        "warmup": warmup,
        "frames_in_window": predictor.frames_in_window,
        "single_frame_ms_median": round(single, 3),
        "fused_streaming_ms_median": round(fused, 3),
        "single_frame_ms_mean": round(statistics.fmean(single_ms), 3),
        "fused_streaming_ms_mean": round(statistics.fmean(fused_ms), 3),
        "single_frame_fps": round(1e3 / single, 2),
        "fused_streaming_fps": round(1e3 / fused, 2),
        "fused_over_single": round(fused / single, 4),
        "fused_over_single_paired_median": round(paired, 4),
        "goal_fused_over_single": 1.05,
    }


def measure_precisions(cfg: ModelConfig, precisions: tuple[str, ...], frames: int = 40,
                       device: str | torch.device = "cpu", warmup: int = 2) -> dict:
    """Time the single-frame pass (`StreamingPredictor.step_raw` with T = 1: preprocessing, backbone,
    transformer, heads) at each of `precisions`, alternating per frame on one randomly initialised
    model; `<p>_over_<first>` is the speed of each against the first (median of per-frame ratios)."""
    device = resolve_device(device)
    model, catalog, K = _bench_model(cfg, device)
    predictors = {p: StreamingPredictor(model, catalog, device=device, window=1, precision=p)
                  for p in precisions}
    w, h = model.cfg.image_size
    image = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
    runs = {p: lambda image, p=p: predictors[p].step_raw(image, K) for p in precisions}
    times = _alternating_ms(runs, [image], frames, warmup, device)
    first = precisions[0]
    result: dict = {"device": str(device), "device_name": device_name(device), "frames": frames,
                    "image_size": [w, h], "torch_threads": torch.get_num_threads(),
                    "what": "single-frame pass (T = 1) on one frame, preprocessing included",
                    "runs": {p: {"precision_used": predictors[p].precision,
                                 "ms_median": round(statistics.median(times[p]), 3),
                                 "fps": round(1e3 / statistics.median(times[p]), 2)} for p in precisions}}
    for p in precisions[1:]:
        paired = statistics.median(a / b for a, b in zip(times[first], times[p], strict=True))
        result[f"{p}_over_{first}"] = round(paired, 4)
    return result


def load_model_config(path: str | Path | None) -> ModelConfig:
    """The `model:` section of a YAML config, or the lite fallback when `path` is None."""
    if path is None:
        return ModelConfig(**LITE_FALLBACK, source="bench lite fallback")
    data = read_config_yaml(path)
    if not isinstance(data, dict) or not isinstance(data.get("model"), dict):
        raise ValueError(f"{path}: no 'model' mapping")
    return ModelConfig.from_dict(data["model"], source=f"{path} (model)")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="YAML file with a 'model' section (default: the lite fallback)")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS)
    parser.add_argument("--out", help="write the result JSON here")
    args = parser.parse_args(argv)
    result = measure_streaming(load_model_config(args.config), args.frames, args.device,
                               precision=args.precision)
    result["config_file"] = args.config
    text = json.dumps(result, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(text)
    return result


if __name__ == "__main__":
    main()
