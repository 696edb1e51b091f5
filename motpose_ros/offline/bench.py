"""`motpose bench`: every speed measurement of the project in one run on this machine, saved as JSON.

Entries (`--only` picks some; each records its settings):
- `streaming`: single-frame vs fused streaming inference time (motpose_core.bench.inference);
- `node`: node end-to-end latency p50 / p99 vs the node's model time (motpose_ros.offline.bench_node),
  with the Fast DDS profile for large images the README recommends (config/fastdds_large_images.xml),
  then the live run with Fast DDS's default transports and its builtin large-data mode;
- `replay`: direct replay throughput of bags/pick_targeted vs the model's rate (`measure_replay`);
- `generation`: `motpose generate` frames/s at 640x480 and 320x240 (motpose_core.bench.generation);
- `training`: training frames/s, forward + loss + backward + step (motpose_core.bench.training);
- `precision`: the single-frame model pass and the training step at fp32, bf16 and auto
  (motpose_core.precision), each pair alternating in one run: the speed-ups of auto and bf16 over fp32;
- `flops`: the model's achieved GFLOP/s in a single-frame forward at --precision (FLOPs counted with
  torch.utils.flop_counter, divided by the measured time) next to the machine's float32 and bfloat16
  matrix multiply GFLOP/s (torch.mm); `model_over_peak` divides by the faster of the two
  (motpose_core.bench.flops).
Every entry runs the model at --precision (default auto: bf16 where the CPU has bf16 units).
The JSON holds one key per entry that ran, a `machine` section, the `model` measured and a `ratios`
summary. Without --checkpoint the shipped
models/motpose_lite.pt is used, or, when it does not exist, a randomly initialised model of the lite
config (config/synpick_lite.yaml, model section): speed does not depend on the weights. The file is
written atomically once every selected entry has run; a failed entry is recorded with its error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from motpose_core.model.config import ModelConfig
from motpose_core.precision import PRECISIONS

REPO = Path(__file__).resolve().parents[2]
LITE_CONFIG = REPO / "config" / "synpick_lite.yaml"
REPLAY_BAG = REPO / "bags" / "pick_targeted"
DEFAULT_OUT = Path("benchmarks") / "bench.json"
ENTRIES = ("streaming", "node", "replay", "generation", "training", "precision", "flops")
PRECISION_RUNS = ("fp32", "bf16", "auto")

# Per entry: settings of the full run and of --quick (tests, smoke runs).
SETTINGS: dict[str, dict[str, dict[str, Any]]] = {
    "streaming": {"full": {"frames": 120}, "quick": {"frames": 3}},
    "node": {"full": {"frames": 100, "overload_s": 15.0, "image_size": [640, 480],
                      "compare_transports": ["default", "large_data"]},
             "quick": {"frames": 10, "overload_s": 2.0, "image_size": [320, 240],
                       "compare_transports": ["default"]}},
    "replay": {"full": {"bag": str(REPLAY_BAG), "repeats": 2},
               "quick": {"bag": str(REPLAY_BAG), "repeats": 1}},
    "generation": {"full": {"resolutions": [[640, 480], [320, 240]], "frames": 60, "sequences": 2,
                            "workers": 2},
                   "quick": {"resolutions": [[640, 480], [320, 240]], "frames": 2, "sequences": 1,
                             "workers": 1}},
    "training": {"full": {"config": str(LITE_CONFIG), "steps": 10, "warmup": 2},
                 "quick": {"config": str(LITE_CONFIG), "steps": 1, "warmup": 1}},
    "precision": {"full": {"config": str(LITE_CONFIG), "frames": 40, "train_steps": 6, "warmup": 2},
                  "quick": {"config": str(LITE_CONFIG), "frames": 2, "train_steps": 1, "warmup": 1}},
    "flops": {"full": {"repeats": 20, "matmul_size": 1024, "matmul_repeats": 20},
              "quick": {"repeats": 2, "matmul_size": 512, "matmul_repeats": 3}},
}


class BenchError(ValueError):
    """A problem with the command's inputs, reported without a traceback."""


@dataclass
class ModelSource:
    """The model every entry measures: its config, a checkpoint file of it and where it came from."""

    cfg: ModelConfig
    checkpoint: Path
    description: str
    random: bool


def model_source(checkpoint: Path | None, tmp: Path) -> ModelSource:
    """The given checkpoint, else the shipped one, else a random lite model saved under `tmp`."""
    from motpose_core import checkpoint as ckpt
    from motpose_core.bench.inference import load_model_config
    from motpose_core.model.motpose import MOTPose
    from motpose_ros.runtime.pipeline import find_shipped_checkpoint

    path = checkpoint if checkpoint is not None else find_shipped_checkpoint()
    if path is not None:
        try:
            _, cfg, _ = ckpt.read_checkpoint(path)
        except ckpt.CheckpointError as exc:
            raise BenchError(str(exc)) from exc
        return ModelSource(cfg, path, str(path), False)
    cfg = dataclasses.replace(load_model_config(LITE_CONFIG), pretrained=None)
    torch.manual_seed(0)
    saved = ckpt.save_checkpoint(tmp / "random_lite.pt", MOTPose(cfg, load_pretrained=False), cfg)
    note = (f"randomly initialised model of {LITE_CONFIG.relative_to(REPO)} (model section): "
            f"{ckpt.SHIPPED_CHECKPOINT} does not exist and no --checkpoint was given; speed does not "
            "depend on the weights")
    return ModelSource(cfg, saved, note, True)


# ---- the entries ----------------------------------------------------------------------------------


def bench_streaming(src: ModelSource, device: str, s: dict, precision: str = "auto") -> dict:
    from motpose_core.bench.inference import measure_streaming

    return measure_streaming(src.cfg, s["frames"], device, precision=precision)


def bench_node(src: ModelSource, device: str, s: dict, precision: str = "auto") -> dict:
    """With the README's Fast DDS profile for large images (live and overload runs), then the live
    run again with each of the `compare_transports` (motpose_ros.offline.bench_node.TRANSPORTS); each run in
    a fresh process (measure_node_latency_isolated)."""
    from motpose_ros.offline.bench_node import measure_node_latency_isolated

    def run(transport: str, overload_s: float) -> dict:
        return measure_node_latency_isolated(src.checkpoint, frames=s["frames"],
                                             image_size=tuple(s["image_size"]), device=device,
                                             overload_s=overload_s, transport=transport,
                                             precision=precision)

    result = run("large_images", s["overload_s"])
    result["other_transports"] = {}
    for name in s["compare_transports"]:
        other = run(name, 0.0)
        result["other_transports"][name] = {key: other[key] for key in ("live", "goal")}
    return result


def measure_replay(bag: str | Path, checkpoint: str | Path, device: str = "cpu", repeats: int = 2,
                   precision: str = "auto") -> dict:
    """Direct-mode replay throughput vs the model's own single-frame rate on the same images.

    The model rate steps a StreamingPredictor over the bag's images, decoded beforehand and held in
    memory; the replay rate is a full direct `replay` (bag reading, decoding, model, tracker,
    messages, result-bag writing) in frames per second of its processing loop. The rate including
    start-up (model loading, bag scan, input copy, CSV, evaluation) is reported beside it. Each is
    the best of `repeats` runs, alternated so both see the same machine load. `ratio_in_loop` is
    immune to the machine's speed changing between those runs: the time of the model's steps inside
    the replay loop over the loop's time, from the same frames at the same time (best run).
    """
    from motpose_core.catalog import load_catalog
    from motpose_core.checkpoint import load_checkpoint
    from motpose_core.model.streaming import StreamingPredictor
    from motpose_ros.offline.bag.frames import model_inputs
    from motpose_ros.offline.replay import ReplaySettings, replay
    from motpose_ros.runtime.pipeline import fallback_camera

    settings = ReplaySettings(Path(checkpoint), device=device, precision=precision)
    catalog = load_catalog()
    model, cfg, extra = load_checkpoint(checkpoint, device)
    predictor = StreamingPredictor(model, catalog, device, settings.score_threshold, precision=precision)
    inputs = model_inputs(bag, fallback_camera(cfg, extra))
    model_rates, replay_rates, total_rates, in_loop = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            predictor.reset()
            t0 = time.perf_counter()
            for rgb, K in inputs:
                predictor.step(rgb, K)
            model_rates.append(len(inputs) / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            res = replay(bag, settings, out=Path(tmp) / f"out{r}", progress=False, log=lambda _: None)
            total_rates.append(res.frames / (time.perf_counter() - t0))
            replay_rates.append(res.fps)
            in_loop.append(res.model_seconds / res.seconds)
    model_fps, replay_fps = max(model_rates), max(replay_rates)
    return {
        "bag": str(bag),
        "frames": len(inputs),
        "device": device,
        "torch_threads": torch.get_num_threads(),
        "model": {"backbone": cfg.backbone, "image_size": list(cfg.image_size), "window": cfg.window,
                  "d_model": cfg.d_model, "enc_layers": cfg.enc_layers, "dec_layers": cfg.dec_layers,
                  "num_queries": cfg.num_queries},
        "model_fps": model_fps,
        "replay_fps": replay_fps,
        "ratio": replay_fps / model_fps,
        "ratio_in_loop": max(in_loop),
        "replay_fps_including_startup": max(total_rates),
        "goal_ratio": 0.9,
        "repeats": repeats,
    }


def bench_replay(src: ModelSource, device: str, s: dict, precision: str = "auto") -> dict:
    return measure_replay(s["bag"], src.checkpoint, device, repeats=s["repeats"], precision=precision)


def bench_generation(src: ModelSource, device: str, s: dict, precision: str = "auto") -> dict:
    from motpose_core.bench.generation import measure

    runs = [measure(tuple(res), s["frames"], s["sequences"], s["workers"]) for res in s["resolutions"]]
    return {"device": "cpu (pybullet)", "runs": runs,
            "frames_per_s": {r["resolution"]: r["frames_per_s"] for r in runs}}


def _train_config(src: ModelSource, device: str, path: str):
    from motpose_core.train.config import load_train_config

    cfg = load_train_config(path)
    cfg.model = dataclasses.replace(src.cfg, pretrained=None)
    cfg.device = device
    return cfg


def bench_training(src: ModelSource, device: str, s: dict, precision: str = "auto") -> dict:
    from motpose_core.bench.training import measure_training

    result = measure_training(_train_config(src, device, s["config"]), s["steps"], s["warmup"],
                              precisions=(precision,))
    result["model_from"] = src.description
    return result


def bench_precision(src: ModelSource, device: str, s: dict, precision: str = "auto") -> dict:
    """Inference and training at fp32, bf16 and auto; `<p>_over_fp32` = speed-up of p over fp32."""
    from motpose_core.bench.inference import measure_precisions
    from motpose_core.bench.training import measure_training
    from motpose_core.precision import cpu_flags, cpu_has_bf16

    cfg = _train_config(src, device, s["config"])
    inference = measure_precisions(src.cfg, PRECISION_RUNS, s["frames"], device, s["warmup"])
    training = measure_training(cfg, s["train_steps"], s["warmup"], precisions=PRECISION_RUNS)
    fp32_fps = training["runs"]["fp32"]["frames_per_s"]
    for p in PRECISION_RUNS[1:]:
        training[f"{p}_over_fp32"] = round(training["runs"][p]["frames_per_s"] / fp32_fps, 4)
    return {"auto_is": inference["runs"]["auto"]["precision_used"], "cpu_bf16_units": cpu_has_bf16(),
            "cpu_bf16_flags": sorted(f for f in cpu_flags() if "bf16" in f or f.startswith("amx")),
            "inference": inference, "training": training}


def bench_flops(src: ModelSource, device: str, s: dict, precision: str = "auto") -> dict:
    from motpose_core.bench.flops import measure_flops

    return measure_flops(src.checkpoint, device, precision, s["repeats"], s["matmul_size"],
                         s["matmul_repeats"])


RUNNERS: dict[str, Callable[[ModelSource, str, dict, str], dict]] = {
    "streaming": bench_streaming, "node": bench_node, "replay": bench_replay,
    "generation": bench_generation, "training": bench_training, "precision": bench_precision,
    "flops": bench_flops,
}


# ---- the report -------------------------------------------------------------------------------------


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine(device: str) -> dict:
    from motpose_core.device import resolve_device

    dev = resolve_device(device)
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "cores_usable": len(os.sched_getaffinity(0)),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "device": str(dev),
            "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None,
            "platform": platform.platform(), "python": platform.python_version(),
            "loadavg": [round(v, 2) for v in os.getloadavg()]}


def _get(entries: dict, *keys: str) -> float | None:
    value: Any = entries
    for key in keys:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value if isinstance(value, int | float) else None


def ratios(entries: dict) -> dict:
    """The headline ratios of the entries that ran (None where an entry did not run or failed)."""
    return {"fused_over_single": _get(entries, "streaming", "fused_over_single"),
            "node_overhead_fraction_p50": _get(entries, "node", "live", "node_overhead_fraction_p50"),
            "node_overhead_fraction_p50_default_transport": _get(
                entries, "node", "other_transports", "default", "live", "node_overhead_fraction_p50"),
            "replay_over_model": _get(entries, "replay", "ratio"),
            "replay_over_model_in_loop": _get(entries, "replay", "ratio_in_loop"),
            "model_gflops_over_matmul_gflops": _get(entries, "flops", "model_over_matmul"),
            "model_gflops_over_peak": _get(entries, "flops", "model_over_peak"),
            "inference_auto_over_fp32": _get(entries, "precision", "inference", "auto_over_fp32"),
            "training_auto_over_fp32": _get(entries, "precision", "training", "auto_over_fp32"),
            "inference_bf16_over_fp32": _get(entries, "precision", "inference", "bf16_over_fp32"),
            "training_bf16_over_fp32": _get(entries, "precision", "training", "bf16_over_fp32")}


def _finite(value: Any) -> Any:
    """JSON-safe copy: NaN / inf -> None, tuples and paths -> lists and strings."""
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_atomic(path: Path, data: dict) -> None:
    """Write JSON to a temporary sibling, then rename it over `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(_finite(data), indent=2, allow_nan=False) + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def run_entries(names: list[str], src: ModelSource, device: str, quick: bool, progress: bool,
                log: Callable[[str], None], precision: str = "auto") -> dict:
    """Run the named entries in order; each result carries its settings and wall time."""
    entries: dict[str, dict] = {}
    threads = torch.get_num_threads()
    with tqdm(names, desc="bench", unit="entry", disable=not progress) as bar:
        for name in bar:
            bar.set_postfix_str(name)
            settings = SETTINGS[name]["quick" if quick else "full"]
            t0 = time.perf_counter()
            try:
                result = RUNNERS[name](src, device, settings, precision)
            except Exception as exc:  # a failed entry is recorded; the others still run
                result = {"error": f"{type(exc).__name__}: {exc}"}
            finally:
                torch.set_num_threads(threads)  # an entry may change it (the node benchmark does)
            result = {"settings": settings, **result, "wall_s": round(time.perf_counter() - t0, 2)}
            entries[name] = result
            log(f"{name}: {summary_line(name, result)}")
    return entries


def summary_line(name: str, r: dict) -> str:
    """One line with an entry's headline numbers."""
    if "error" in r:
        return f"FAILED ({r['error']})"
    if name == "streaming":
        return (f"single {r['single_frame_ms_median']} ms, fused {r['fused_streaming_ms_median']} ms "
                f"(x{r['fused_over_single']})")
    if name == "node":
        live = r["live"]
        others = "".join(f"; {o['live']['node_overhead_fraction_p50']} with the {name} transport"
                         for name, o in r.get("other_transports", {}).items())
        return (f"end-to-end p50 {live['latency_ms']['p50']} ms, p99 {live['latency_ms']['p99']} ms, "
                f"node model p50 {live['node_model_ms_p50']} ms "
                f"(overhead {live['node_overhead_fraction_p50']} with the large_images profile{others})")
    if name == "replay":
        return (f"replay {r['replay_fps']:.2f} frames/s, model {r['model_fps']:.2f} frames/s "
                f"(ratio {r['ratio']:.3f}; in the loop {r['ratio_in_loop']:.3f})")
    if name == "generation":
        return ", ".join(f"{k}: {v} frames/s" for k, v in r["frames_per_s"].items())
    if name == "training":
        return f"{r['frames_per_s']} frames/s ({r['step_s']} s per step, {r['precision_used']})"
    if name == "precision":
        inf, tr = r["inference"], r["training"]
        return (f"auto = {r['auto_is']}; over fp32: inference auto x{inf['auto_over_fp32']}, "
                f"bf16 x{inf['bf16_over_fp32']}; training auto x{tr['auto_over_fp32']}, "
                f"bf16 x{tr['bf16_over_fp32']}")
    return (f"model {r['model_gflops_per_s']} GFLOP/s at {r['precision_used']} ({r['gflop_per_frame']} "
            f"GFLOP per frame), matmul fp32 {r['matmul']['gflops_per_s']} / bf16 "
            f"{r['matmul_bf16']['gflops_per_s']} GFLOP/s (x{r['model_over_peak']} of the peak)")


# ---- command line -------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="FILE.json",
                        help=f"result JSON (default {DEFAULT_OUT})")
    parser.add_argument("--only", nargs="+", default=None, metavar="NAME",
                        help=f"run only these entries ({', '.join(ENTRIES)})")
    parser.add_argument("--checkpoint", type=Path, default=None, metavar="FILE",
                        help="model checkpoint (default: models/motpose_lite.pt, else a random lite model)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS,
                        help="compute precision of every entry (auto: bf16 where the CPU / GPU has bf16 "
                             "units, else fp32)")
    parser.add_argument("--quick", action="store_true", help="tiny frame counts (tests and smoke runs)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def selected(only: list[str] | None) -> list[str]:
    if not only:
        return list(ENTRIES)
    unknown = [n for n in only if n not in ENTRIES]
    if unknown:
        raise BenchError(f"unknown benchmark {', '.join(map(repr, unknown))}; "
                         f"valid names: {', '.join(ENTRIES)}")
    return [n for n in ENTRIES if n in only]


def command_line(args: argparse.Namespace) -> str:
    parts = ["motpose bench", "--out", str(args.out), "--device", args.device, "--precision", args.precision]
    if args.only:
        parts += ["--only", *args.only]
    if args.checkpoint is not None:
        parts += ["--checkpoint", str(args.checkpoint)]
    if args.quick:
        parts.append("--quick")
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    from motpose_core.device import resolve_device

    try:
        names = selected(args.only)
        try:
            resolve_device(args.device)
        except ValueError as exc:
            raise BenchError(str(exc)) from exc
        with tempfile.TemporaryDirectory(prefix="motpose_bench_") as tmp:
            src = model_source(args.checkpoint, Path(tmp))
            log = print if args.no_progress else tqdm.write
            log(f"model: {src.description}")
            started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            entries = run_entries(names, src, args.device, args.quick, not args.no_progress, log,
                                  args.precision)
    except BenchError as exc:
        print(f"motpose bench: error: {exc}", file=sys.stderr)
        return 2
    report = {
        "command": command_line(args),
        "started": started,
        "quick": bool(args.quick),
        "machine": machine(args.device),
        "model": {"source": src.description, "random_weights": src.random, "config": src.cfg.to_dict()},
        **entries,
        "ratios": ratios(entries),
    }
    write_atomic(args.out, report)
    failed = [n for n, r in entries.items() if "error" in r]
    print(f"written to {args.out}" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0
