"""How many frames of a raw camera stream reach `motpose_node` on one machine (issue 25, item 4).

    .venv/bin/python tools/research/bench_transport.py --out benchmarks/transport.json

Each case starts the node (a separate process, the shipped model on the CPU, `config/node.yaml`
plus the case's parameters) and a camera-driver stand-in (another process) that publishes
640x480 bgr8 images with camera_info at a fixed rate, stamped with the time of publication, with
the QoS a driver uses: `reliable` (rclpy's default profile, keep last 10; usb_cam, realsense) or
`sensor_data` (best effort, keep last 5). `profile` is the Fast DDS setting of both processes:
`default` (no profile file) or `large_images` (config/fastdds_large_images.xml, as the README
says). After the last frame the node's /diagnostics totals give how many frames it received, its
estimate of the frames lost upstream and its temporal-buffer resets; lost = published - received.
Every case runs on its own ROS domain with localhost-only discovery. Prints one line per case and
writes the JSON.
"""

from __future__ import annotations

import argparse
import array
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PROFILE = REPO / "config" / "fastdds_large_images.xml"
W, H = 640, 480
NODE_START_S = 120.0
# (name, node parameters, driver QoS, Fast DDS profile, rate Hz, seconds)
OLD_DEFAULTS = {"qos_reliability": "best_effort", "qos_depth": 1}  # the defaults before issue 25
CASES = [
    ("old defaults, reliable driver, 30 Hz", OLD_DEFAULTS, "reliable", "default", 30.0, 10.0),
    ("old defaults, reliable driver, 3 Hz", OLD_DEFAULTS, "reliable", "default", 3.0, 10.0),
    ("defaults, reliable driver, 30 Hz", {}, "reliable", "default", 30.0, 10.0),
    ("defaults, reliable driver, 3 Hz", {}, "reliable", "default", 3.0, 10.0),
    ("defaults, sensor-data driver, 30 Hz", {}, "sensor_data", "default", 30.0, 10.0),
    ("defaults, sensor-data driver, large-images profile, 30 Hz", {}, "sensor_data", "large_images", 30.0,
     10.0),
    ("defaults, reliable driver, large-images profile, 30 Hz", {}, "reliable", "large_images", 30.0, 10.0),
]


def _dds_env(domain_id: int, profile: str) -> dict[str, str]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    env.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)
    env.pop("FASTDDS_BUILTIN_TRANSPORTS", None)
    if profile == "large_images":
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


def publish(qos_name: str, rate: float, seconds: float) -> int:
    """The driver stand-in: wait for the node's subscription, publish, print the count published."""
    import numpy as np
    import rclpy
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image

    rclpy.init()
    node = rclpy.create_node("camera_driver")
    qos = qos_profile_sensor_data if qos_name == "sensor_data" else QoSProfile(depth=10)
    pub = node.create_publisher(Image, "image", qos)
    info_pub = node.create_publisher(CameraInfo, "camera_info", qos)
    deadline = time.monotonic() + NODE_START_S
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.1)
    if pub.get_subscription_count() == 0:
        print("no subscriber", file=sys.stderr)
        return 1
    time.sleep(2.0)  # discovery of every endpoint settles
    rng = np.random.default_rng(0)
    frames = [array.array("B", rng.integers(0, 256, H * W * 3, dtype=np.uint8).tobytes()) for _ in range(4)]
    info = CameraInfo(width=W, height=H, distortion_model="plumb_bob", d=[0.0] * 5,
                      k=[600.0, 0.0, 319.5, 0.0, 600.0, 239.5, 0.0, 0.0, 1.0],
                      r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                      p=[600.0, 0.0, 319.5, 0.0, 0.0, 600.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0])
    n = round(rate * seconds)
    start = time.monotonic()
    for i in range(n):
        while time.monotonic() < start + i / rate:
            time.sleep(0.001)
        stamp = node.get_clock().now().to_msg()
        msg = Image(height=H, width=W, encoding="bgr8", step=W * 3, data=frames[i % 4])
        msg.header.stamp, msg.header.frame_id = stamp, "camera_color_optical_frame"
        info.header = msg.header
        info_pub.publish(info)
        pub.publish(msg)
    time.sleep(1.0)  # reliable: let the last samples be acknowledged
    print(n)
    node.destroy_node()
    rclpy.shutdown()
    return 0


class DiagnosticsWatch:
    """Keeps the last /diagnostics values of the node (an rclpy participant in this process)."""

    def __init__(self, domain_id: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("transport_bench", context=self.context)
        self.values: dict[str, str] = {}
        self._lock = threading.Lock()
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith("motpose_node:"):
                with self._lock:
                    self.values = {kv.key: kv.value for kv in status.values}

    def get(self) -> dict[str, str]:
        with self._lock:
            return dict(self.values)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        self.context.shutdown()


def run_case(index: int, name: str, params: dict, qos: str, profile: str, rate: float, seconds: float,
             log_dir: Path) -> dict:
    domain_id = 1 + (os.getpid() + 7 * index) % 200
    env = _dds_env(domain_id, profile)
    args = [sys.executable, "-m", "motpose_ros.runtime.node", "--ros-args",
            "--params-file", str(REPO / "config" / "node.yaml")]
    for key, value in params.items():
        args += ["-p", f"{key}:={value}"]
    node_log = (log_dir / f"node_{index}.log").open("w")
    node = subprocess.Popen(args, cwd=REPO, env=env, stdout=node_log, stderr=subprocess.STDOUT)
    watch = DiagnosticsWatch(domain_id)
    try:
        driver_args = [sys.executable, __file__, "--publish", qos, "--rate", str(rate),
                       "--seconds", str(seconds)]
        driver = subprocess.run(driver_args, cwd=REPO, env=env, capture_output=True, text=True,
                                timeout=NODE_START_S + seconds + 30)
        if driver.returncode != 0:
            raise RuntimeError(f"{name}: the driver failed: {driver.stderr[-2000:]}")
        published = int(driver.stdout.strip().splitlines()[-1])
        time.sleep(2.5)  # two diagnostics periods after the last frame
        values = watch.get()
    finally:
        watch.close()
        node.terminate()
        node.wait(timeout=30)
        node_log.close()
    received = int(values.get("frames_received", 0))
    return {
        "case": name, "node_params": params, "driver_qos": qos, "fastdds_profile": profile, "rate_hz": rate,
        "published": published, "received": received, "lost": published - received,
        "lost_pct": round(100.0 * (published - received) / published, 2),
        "lost_upstream_estimate": int(values.get("frames_lost_upstream", 0)),
        "dropped_by_node_while_busy": int(values.get("dropped_frames", 0)),
        "processed": int(values.get("frames_processed", 0)),
        "buffer_resets": int(values.get("buffer_resets", 0)),
        "input_qos": values.get("input_qos", ""),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "transport.json")
    parser.add_argument("--cases", type=int, nargs="*", help="run only these cases (indices into CASES)")
    parser.add_argument("--publish", choices=("reliable", "sensor_data"), help=argparse.SUPPRESS)
    parser.add_argument("--rate", type=float, default=30.0, help=argparse.SUPPRESS)
    parser.add_argument("--seconds", type=float, default=10.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.publish:
        return publish(args.publish, args.rate, args.seconds)
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_transport_") as tmp:
        for i, case in enumerate(CASES):
            if args.cases is not None and i not in args.cases:
                continue
            res = run_case(i, *case, log_dir=Path(tmp))
            results.append(res)
            print(f"{res['case']}: {res['published']} published, {res['received']} received "
                  f"({res['lost_pct']:.1f} % lost; node estimate {res['lost_upstream_estimate']}), "
                  f"{res['buffer_resets']} buffer resets, input {res['input_qos']}", flush=True)
    shown = args.out.resolve().relative_to(REPO) if args.out.resolve().is_relative_to(REPO) else args.out
    out = {"command": f"tools/research/bench_transport.py --out {shown}",
           "machine": f"{platform.machine()}, {os.cpu_count()} cores",
           "image": f"{W}x{H} bgr8", "model": "shipped (models/motpose_lite.pt), cpu, 1 thread",
           "cases": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
