"""Node latency benchmark (not a test): the model's own per-frame time vs the node end to end.

`measure_node_latency(checkpoint, frames, rate_hz)` times the streaming predictor in this process,
then starts `motpose_node` as a separate process (isolated ROS domain, localhost discovery),
publishes `frames` images at `rate_hz` and measures image published -> detections received
(p50 / p99) and the sustained rate. An overload run publishes faster than the node can process
and reports that latency stays bounded (live mode drops frames instead of queueing) and the
node's resident memory at the start and the end. Goal: node overhead <= 10 % of the model time
at p50 (overhead = end-to-end p50 - the node's own model time p50, from its /diagnostics; the
part spent inside the node, callback to published minus model, is reported separately, the rest
is DDS transport of the image and the detections).

`transport` names the Fast DDS transport setup of both processes (TRANSPORTS): "large_images" is
the profile the README recommends for a camera on the same machine (config/fastdds_large_images.xml:
a 16 MB shared-memory segment per participant); "default" leaves Fast DDS's defaults, whose 512 KB
segment cannot hold a 640x480 rgb8 image (921 KB): the writer then waits for the reader to free
fragments, about 12 ms per image on our machine; "large_data" is Fast DDS's builtin large-data mode
(FASTDDS_BUILTIN_TRANSPORTS), which keeps the small segment and measured no better here.

    python -m motpose_ros.offline.bench_node --out benchmarks/node_latency.json
    python -m motpose_ros.offline.bench_node --checkpoint model.pt --frames 200 --rate 10 --transport default
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from motpose_core.precision import PRECISIONS
from motpose_ros.offline.environment import LOCAL_DISCOVERY, node_process_env, scoped_environ
from motpose_ros.offline.node_client import NodeProcess, RosClient, private_domain_id

REPO = Path(__file__).resolve().parents[2]
OVERHEAD_GOAL = 0.10
LARGE_IMAGES_PROFILE = REPO / "config" / "fastdds_large_images.xml"
PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"  # Fast DDS 2.x (Jazzy)
BUILTIN_ENV = "FASTDDS_BUILTIN_TRANSPORTS"
# transport setup name -> the environment of both processes (None: variable removed)
TRANSPORTS: dict[str, dict[str, str | None]] = {
    "large_images": {PROFILE_ENV: str(LARGE_IMAGES_PROFILE), BUILTIN_ENV: None},
    "default": {PROFILE_ENV: None, BUILTIN_ENV: None},
    "large_data": {PROFILE_ENV: None, BUILTIN_ENV: "LARGE_DATA?max_msg_size=4MB"},
}


def _pct(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else float("nan")


def _summary(ms: list[float]) -> dict[str, float]:
    return {"p50": round(_pct(ms, 50), 3), "p99": round(_pct(ms, 99), 3),
            "max": round(max(ms), 3) if ms else None, "count": len(ms)}


def bench_checkpoint(path: Path) -> Path:
    """A randomly initialised checkpoint of the lite model of benchmarks/model_speed.json
    (speed does not depend on the weights)."""
    import torch

    from motpose_core.bench.inference import LITE_FALLBACK
    from motpose_core.checkpoint import save_checkpoint
    from motpose_core.model.config import ModelConfig
    from motpose_core.model.motpose import MOTPose

    cfg = ModelConfig(**LITE_FALLBACK)
    torch.manual_seed(0)
    return save_checkpoint(path, MOTPose(cfg, load_pretrained=False), cfg)


def _camera(checkpoint: Path, image_size: tuple[int, int]) -> tuple[np.ndarray, dict[str, Any]]:
    from motpose_core.checkpoint import read_checkpoint
    from motpose_core.geometry import scale_intrinsics
    from motpose_ros.runtime.pipeline import fallback_camera

    _, cfg, extra = read_checkpoint(checkpoint)
    K, (w, h) = fallback_camera(cfg, extra)
    K = scale_intrinsics(K, image_size[0] / w, image_size[1] / h)
    info = {"backbone": cfg.backbone, "d_model": cfg.d_model, "layers": [cfg.enc_layers, cfg.dec_layers],
            "num_queries": cfg.num_queries, "input_size": list(cfg.image_size), "window": cfg.window}
    return K, info


def measure_model_time(checkpoint: Path, images: list[np.ndarray], K: np.ndarray, device: str = "cpu",
                       score_threshold: float = 0.0, warmup: int = 5, precision: str = "auto") -> list[float]:
    """Per-frame milliseconds of StreamingPredictor.step (the model alone, window filled) here."""
    from motpose_core.catalog import load_catalog
    from motpose_core.checkpoint import load_checkpoint
    from motpose_core.model.streaming import StreamingPredictor

    model, _, _ = load_checkpoint(checkpoint, device)
    predictor = StreamingPredictor(model, load_catalog(), device, score_threshold, precision=precision)
    times = []
    for i in range(warmup + len(images)):
        t0 = time.perf_counter()
        predictor.step(images[i % len(images)], K)
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return times


class _Client:
    """Publisher of images and subscriber of detections/diagnostics, in an isolated rclpy context."""

    def __init__(self, domain_id: int, reliable: bool) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import CameraInfo, Image
        from vision_msgs.msg import Detection3DArray

        self.ros = RosClient("motpose_bench_client", domain_id)
        self.node = self.ros.node
        in_qos = qos_profile_sensor_data
        if reliable:
            in_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
        self.image_pub = self.node.create_publisher(Image, "image", in_qos)
        self.info_pub = self.node.create_publisher(CameraInfo, "camera_info", in_qos)
        out_qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self._lock = threading.Lock()
        self.received: dict[int, tuple[float, float]] = {}  # stamp -> (arrival, deserialised) monotonic
        # per diagnostics period: node model p50, node latency p50 (received -> published), frames, total
        self.periods: list[tuple[float, float, int, int]] = []
        self.diag_values: dict[str, str] = {}
        # raw: the arrival time is taken before the Python deserialisation (see _on_detections)
        self._deserialize_detections = lambda raw: deserialize_message(raw, Detection3DArray)
        self.node.create_subscription(Detection3DArray, "/motpose_node/detections", self._on_detections,
                                      out_qos, raw=True)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, out_qos)

    def _on_detections(self, raw: bytes) -> None:
        """Received = taken from DDS here, before rclpy converts the message to Python objects (~3 ms
        for a 30-detection array on our machine: the consumer's cost, not the node's); the time after
        the conversion is kept too."""
        arrived = time.monotonic()
        msg = self._deserialize_detections(raw)
        key = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self._lock:
            self.received.setdefault(key, (arrived, time.monotonic()))

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if "motpose_node" not in status.name:
                continue
            values = {kv.key: kv.value for kv in status.values}
            processed = int(values.get("frames_processed", 0))
            with self._lock:
                self.diag_values = values
                previous = self.periods[-1][3] if self.periods else 0
                model_p50 = float(values.get("model_ms_p50", 0.0))
                latency_p50 = float(values.get("latency_ms_p50", 0.0))
                self.periods.append((model_p50, latency_p50, processed - previous, processed))

    def wait_ready(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.image_pub.get_subscription_count() > 0 and self.node.count_publishers(
                    "/motpose_node/detections") > 0:
                return True
            time.sleep(0.1)
        return False

    def run(self, messages: list, rate_hz: float, settle_s: float = 5.0) -> dict[str, Any]:
        """Publish the (pre-built) messages at rate_hz, restamped now; latency per received frame."""
        from builtin_interfaces.msg import Time

        sent: dict[int, float] = {}
        period = 1.0 / rate_hz
        t0 = time.monotonic()
        for i, (image, info) in enumerate(messages):
            target = t0 + i * period
            delay = target - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            ns = time.time_ns()
            stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
            image.header.stamp = info.header.stamp = stamp
            self.info_pub.publish(info)
            sent[ns] = time.monotonic()
            self.image_pub.publish(image)
        t_end = time.monotonic()
        last = max(sent)
        deadline = time.monotonic() + settle_s
        while time.monotonic() < deadline:
            with self._lock:
                if last in self.received:
                    break
            time.sleep(0.01)
        time.sleep(0.2)
        with self._lock:
            got = {k: self.received[k] for k in sent if k in self.received}
        keys = sorted(got)
        latencies = [(got[k][0] - sent[k]) * 1e3 for k in keys]
        deserialised = [(got[k][1] - sent[k]) * 1e3 for k in keys]
        arrivals = [a for a, _ in got.values()]
        span = (max(arrivals) - min(arrivals)) if len(got) > 1 else float("nan")
        return {"frames_sent": len(sent), "frames_received": len(got),
                "publish_rate_hz": round(len(sent) / max(t_end - t0, 1e-9), 2),
                "sustained_rate_hz": round((len(got) - 1) / span, 2) if len(got) > 1 else None,
                "latency_ms": latencies,
                "latency_ms_p50_python_message": round(_pct(deserialised, 50), 3)}

    def node_times(self, since: int) -> tuple[float, float]:
        """Frame-weighted medians over the diagnostics periods after `since` of the node's model time
        and of its own overhead (latency from callback to published minus model time), in ms."""
        with self._lock:
            rows = [(m, lat, c) for m, lat, c, _ in self.periods[since:] if c > 0]
        if not rows:
            return float("nan"), float("nan")
        counts = [c for _, _, c in rows]
        model = np.repeat([m for m, _, _ in rows], counts)
        inside = np.repeat([lat - m for m, lat, _ in rows], counts)
        return float(np.median(model)), float(np.median(inside))

    def close(self) -> None:
        self.ros.shutdown()


def _node_process(checkpoint: Path, device: str, score_threshold: float, domain_id: int, reliable: bool,
                  threads: int, log_path: Path, precision: str) -> NodeProcess:
    # discovery and transport come from this process's environment (measure_node_latency sets them)
    params = {"checkpoint": checkpoint, "device": device, "score_threshold": score_threshold,
              "max_gap_s": 5.0, "precision": precision,
              "qos_reliability": "reliable" if reliable else "best_effort"}
    return NodeProcess(params, log_path, params_file=REPO / "config" / "node.yaml", cwd=REPO,
                       env=node_process_env(ROS_DOMAIN_ID=str(domain_id), OMP_NUM_THREADS=str(threads)))


def _messages(images: list[np.ndarray], K: np.ndarray, count: int) -> list:
    from sensor_msgs.msg import CameraInfo
    from std_msgs.msg import Header

    from motpose_ros.runtime.image_conversion import rgb_to_image

    out = []
    for i in range(count):
        image = rgb_to_image(images[i % len(images)], Header(frame_id="bench_camera"), "rgb8")
        info = CameraInfo(width=image.width, height=image.height, k=[float(v) for v in K.reshape(9)])
        info.header.frame_id = "bench_camera"
        out.append((image, info))
    return out


def measure_node_latency(checkpoint: str | Path, frames: int = 100, rate_hz: float | None = None,
                         image_size: tuple[int, int] = (640, 480), device: str = "cpu",
                         score_threshold: float = 0.0, overload_factor: float = 3.0,
                         overload_s: float = 15.0, reliable: bool = True, threads: int = 1,
                         transport: str = "large_images", precision: str = "auto") -> dict[str, Any]:
    """Model time here vs node end to end over DDS (live run at `rate_hz`, then an overload run of
    `overload_s` seconds; 0 skips it).

    rate_hz None: half the model's own rate (the node is never the bottleneck in the live run).
    `reliable`: image QoS of node and publisher (Fast DDS best effort loses fragments of large
    images between processes). `threads`: torch threads, the same here and in the node.
    `transport`: a TRANSPORTS name, the Fast DDS setup of both processes. `precision`: the node's
    parameter and the in-process model's.
    """
    if transport not in TRANSPORTS:
        raise ValueError(f"unknown transport {transport!r}; known: {', '.join(TRANSPORTS)}")
    with scoped_environ({**TRANSPORTS[transport], **LOCAL_DISCOVERY}):
        result = _measure(checkpoint, frames, rate_hz, image_size, device, score_threshold, overload_factor,
                          overload_s, reliable, threads, precision)
    return {"transport": transport, **result}


def measure_node_latency_isolated(checkpoint: str | Path, **kwargs: Any) -> dict[str, Any]:
    """`measure_node_latency` in a fresh interpreter: Fast DDS reads its XML profile file once per
    process, so a later participant of the same process would keep an earlier run's transport
    (this measured the defaults with the profile's 16 MB segment still in place)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(measure_node_latency, checkpoint, **kwargs).result()


def _measure(checkpoint: str | Path, frames: int, rate_hz: float | None, image_size: tuple[int, int],
             device: str, score_threshold: float, overload_factor: float, overload_s: float, reliable: bool,
             threads: int, precision: str) -> dict[str, Any]:
    import torch

    torch.set_num_threads(threads)
    checkpoint = Path(checkpoint)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, size=(image_size[1], image_size[0], 3), dtype=np.uint8) for _ in range(8)]
    K, model_info = _camera(checkpoint, image_size)
    model_ms = measure_model_time(checkpoint, images, K, device, score_threshold, 5, precision)
    domain_id = private_domain_id()
    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(tmp) / "node.log"
        proc = _node_process(checkpoint, device, score_threshold, domain_id, reliable, threads, log_path,
                             precision)
        client = _Client(domain_id, reliable)
        try:
            if not client.wait_ready(120.0):
                raise RuntimeError(f"motpose_node did not start:\n{proc.log()}")
            # warm-up (fills the window) at a third of the model's rate measured here
            client.run(_messages(images, K, 12), 1000.0 / _pct(model_ms, 50) / 3.0)
            time.sleep(1.5)
            warm_model, _ = client.node_times(0)
            model_rate = 1000.0 / warm_model  # the node's own rate now (the machine may be shared)
            rate_hz = round(model_rate / 2.0, 2) if rate_hz is None else float(rate_hz)
            since = len(client.periods)
            live = client.run(_messages(images, K, frames), rate_hz)
            time.sleep(1.5)  # the diagnostics period that holds the last frames
            node_model, node_inside = client.node_times(since)
            overload = None
            if overload_s > 0:
                overload = _overload(client, proc, images, K, overload_factor * model_rate, overload_s)
        finally:
            client.close()
            proc.stop(15.0)
    lat = live.pop("latency_ms")
    overhead = _pct(lat, 50) - node_model
    return {
        "model": model_info,
        "image_size": list(image_size),
        "device": device,
        "precision": precision,
        "torch_threads": threads,
        "image_qos": "reliable" if reliable else "best_effort",
        "score_threshold": score_threshold,
        "model_ms_in_process": _summary(model_ms),
        "live": {
            "rate_hz": rate_hz, **live,
            "latency_ms": _summary(lat),
            "node_model_ms_p50": round(node_model, 3),
            "node_internal_overhead_ms_p50": round(node_inside, 3),
            "node_overhead_ms_p50": round(overhead, 3),
            "node_overhead_fraction_p50": round(overhead / node_model, 4),
        },
        "overload": overload,
        "goal": {"node_overhead_fraction_max": OVERHEAD_GOAL,
                 "met": bool(overhead / node_model <= OVERHEAD_GOAL)},
    }


def _overload(client: _Client, proc: NodeProcess, images: list[np.ndarray], K: np.ndarray,
              rate_hz: float, seconds: float) -> dict[str, Any]:
    """Publish at `rate_hz` (faster than the node runs) for `seconds`: latency over the run (first vs
    last third), frames dropped (from the node's diagnostics) and the node's resident memory."""
    rss_start = proc.rss_mb()
    dropped_before = int(client.diag_values.get("dropped_frames", 0))
    over = client.run(_messages(images, K, int(rate_hz * seconds)), rate_hz)
    time.sleep(1.5)
    lat = over.pop("latency_ms")
    third = max(len(lat) // 3, 1)
    return {"target_rate_hz": round(rate_hz, 2), **over,
            "dropped_frames": int(client.diag_values.get("dropped_frames", 0)) - dropped_before,
            "latency_ms": _summary(lat),
            "latency_ms_p50_first_third": round(_pct(lat[:third], 50), 3),
            "latency_ms_p50_last_third": round(_pct(lat[-third:], 50), 3),
            "rss_mb_start": rss_start, "rss_mb_end": proc.rss_mb()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m motpose_ros.offline.bench_node",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="checkpoint to run (default: a random lite model, see bench_checkpoint)")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--rate", type=float, default=None,
                        help="publish rate of the live run (Hz; default: half the model's rate)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS)
    parser.add_argument("--score-threshold", type=float, default=0.0,
                        help="0 publishes every query: the largest message load")
    parser.add_argument("--overload-s", type=float, default=15.0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (here and in the node)")
    parser.add_argument("--best-effort", action="store_true", help="best-effort image QoS (default reliable)")
    parser.add_argument("--transport", default="large_images", choices=list(TRANSPORTS),
                        help="Fast DDS setup of both processes (module docstring; default: large_images)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "node_latency.json")
    args = parser.parse_args(argv)
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = args.checkpoint or bench_checkpoint(Path(tmp) / "bench_lite.pt")
        result = measure_node_latency(checkpoint, args.frames, args.rate, (args.width, args.height),
                                      args.device, args.score_threshold, overload_s=args.overload_s,
                                      reliable=not args.best_effort, threads=args.threads,
                                      transport=args.transport, precision=args.precision)
    result["checkpoint"] = str(args.checkpoint) if args.checkpoint else "random lite model (bench_checkpoint)"
    given = sys.argv[1:] if argv is None else argv
    result["command"] = "python -m motpose_ros.offline.bench_node " + " ".join(given)
    result["machine"] = {"platform": platform.platform(), "python": platform.python_version(),
                         "cpu_count": os.cpu_count(), "loadavg_start": [round(v, 2) for v in load_start],
                         "loadavg_end": [round(v, 2) for v in os.getloadavg()]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
