"""Speed benchmark: single-frame inference vs fused streaming inference on the same model.

Not a test. `measure_streaming(cfg, frames, device)` builds a randomly initialised model (speed
does not depend on the weights) and times, frame by frame and interleaved (both see the same
machine load; the order alternates per frame), (a) the single-frame path (preprocess, backbone,
transformer, heads, no fusion) and (b) `StreamingPredictor.step_raw` with the full window cache
(preprocess, the same single-frame pass, TEFM / TOFM over T-1 cached frames, caching).
Goal: fused <= 1.05x single-frame.

    python -m motpose_core.model.bench --config config/synpick_lite.yaml --out benchmarks/model_speed.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from motpose_core.catalog import ObjectCatalog, ObjectInfo
from motpose_core.device import resolve_device
from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose
from motpose_core.model.preprocess import prepare_image
from motpose_core.model.streaming import StreamingPredictor
from motpose_core.yamlfile import read_config_yaml

# The lite model used when no config file is given (ResNet-18, small transformer, 320x240).
LITE_FALLBACK = dict(backbone="resnet18", d_model=128, nheads=8, enc_layers=3, dec_layers=3,
                     dim_feedforward=1024, num_queries=30, image_size=(320, 240), window=8,
                     f_train=907.4, depth_prior=1.9)  # the SynPick camera at 320x240


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _dummy_catalog(num_classes: int) -> ObjectCatalog:
    return ObjectCatalog([ObjectInfo(i, f"obj_{i:06d}", 100.0, (50.0, 50.0, 50.0), False)
                          for i in range(1, num_classes + 1)])


@torch.inference_mode()
def _single_frame(model: MOTPose, image: np.ndarray, K: np.ndarray, device: torch.device) -> dict:
    tensor, K_model = prepare_image(image, K, model.cfg.image_size)
    hs, reference = model.encode_frames(tensor[None].to(device))  # (L, 1, N, d), (1, N, 4) or None
    K_t = torch.as_tensor(K_model, dtype=torch.float32, device=device)[None]
    return model.predict(hs[-1], None, K_t, reference)


def measure_streaming(cfg: ModelConfig, frames: int = 40, device: str | torch.device = "cpu",
                      warmup: int | None = None) -> dict:
    """Time single-frame vs fused streaming inference for `frames` frames; a JSON-ready dict."""
    device = resolve_device(device)
    cfg = dataclasses.replace(cfg, pretrained=None)
    torch.manual_seed(0)
    model = MOTPose(cfg).to(device).eval()
    predictor = StreamingPredictor(model, _dummy_catalog(cfg.num_classes), device=device)
    w, h = cfg.image_size
    K = np.array([[cfg.f_train, 0.0, (w - 1) / 2], [0.0, cfg.f_train, (h - 1) / 2], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(8)]
    warmup = cfg.window if warmup is None else warmup  # fills the cache before timing
    runs = {"single": lambda image: _single_frame(model, image, K, device),
            "fused": lambda image: predictor.step_raw(image, K)}
    times: dict[str, list[float]] = {"single": [], "fused": []}
    with torch.inference_mode():
        for i in range(warmup + frames):
            image = images[i % len(images)]
            for name in ("single", "fused") if i % 2 == 0 else ("fused", "single"):
                _synchronize(device)
                t0 = time.perf_counter()
                runs[name](image)
                _synchronize(device)
                if i >= warmup:
                    times[name].append((time.perf_counter() - t0) * 1e3)
    single_ms, fused_ms = times["single"], times["fused"]
    single, fused = statistics.median(single_ms), statistics.median(fused_ms)
    paired = statistics.median(f / s for f, s in zip(fused_ms, single_ms, strict=True))
    return {
        "model": cfg.to_dict(),
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor()
        or platform.machine(),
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
    parser.add_argument("--out", help="write the result JSON here")
    args = parser.parse_args(argv)
    result = measure_streaming(load_model_config(args.config), args.frames, args.device)
    result["config_file"] = args.config
    text = json.dumps(result, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(text)
    return result


if __name__ == "__main__":
    main()
