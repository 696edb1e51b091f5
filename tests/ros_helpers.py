"""Shared utilities for tests that exchange real DDS traffic (node tests, vision_msgs, bag tests).

- Isolation: every test process gets its own ROS domain id (from its pid, 1..101) and discovery
  limited to localhost, so parallel test runs of other engineers never see each other's topics.
- `RosTestContext`: `motpose_ros.offline.node_client.RosClient` (an rclpy context + one test node + an
  executor) in that isolated environment.
- `Collector`: a subscription that keeps what it received (thread-safe, queried by stamp).
- `NodeProcess`: `motpose_ros.offline.node_client.NodeProcess` (`motpose_node` started as a separate
  process with `--ros-args`, its log in a file), isolated like this process.
- Message builders: `stamp_msg`, `image_msg`, `camera_info_msg`; `foreign_bag` writes a bag that is
  not ours (sqlite3, other topic names, raw images, no ground truth).
- Fixtures shared by the node test modules: `tiny_checkpoint_fixture`, `ros_client_fixture`.
Every wait here is bounded by a timeout; nothing blocks forever.
"""

from __future__ import annotations

import array
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from motpose_ros.offline import node_client
from motpose_ros.offline.environment import node_process_env

REPO = Path(__file__).resolve().parent.parent
NODE_NAME = "motpose_node"


def isolate_ros_env(env: dict[str, str] | None = None, domain_id: int | None = None) -> dict[str, str]:
    """Set (in `env`, default os.environ) the variables that keep DDS traffic in this test run."""
    env = os.environ if env is None else env
    env["ROS_DOMAIN_ID"] = str(node_client.private_domain_id() if domain_id is None else domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; the range above replaces it
    env.pop("ROS_STATIC_PEERS", None)
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_LOGGING_BUFFERED_STREAM"] = "0"
    return env


def wait_until(predicate: Callable[[], bool], timeout: float, spin: Callable[[float], None] | None = None,
               period: float = 0.02) -> bool:
    """Poll `predicate` (spinning `spin(period)` between polls when given) until true or timeout."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        if spin is not None:
            spin(period)
        else:
            time.sleep(period)


class RosTestContext(node_client.RosClient):
    """A `RosClient` on this test process's isolated domain (`isolate_ros_env`), or on `domain_id`."""

    def __init__(self, node_name: str = "test_client", domain_id: int | None = None) -> None:
        isolate_ros_env(domain_id=domain_id)
        super().__init__(node_name, int(os.environ["ROS_DOMAIN_ID"]))


def stamp_key(stamp) -> int:
    """Nanoseconds of a builtin_interfaces/Time (a hashable key for matching by stamp)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header_of(msg):
    """The header of a message; a MarkerArray has none: its first marker's (None when empty)."""
    if hasattr(msg, "header"):
        return msg.header
    markers = getattr(msg, "markers", None)
    return markers[0].header if markers else None


def msg_key(msg) -> int | None:
    """`stamp_key` of a message's header (None for an empty MarkerArray)."""
    header = header_of(msg)
    return None if header is None else stamp_key(header.stamp)


class Collector:
    """Subscribes to one topic and keeps every message with its receive time (monotonic)."""

    def __init__(self, node, msg_type, topic: str, qos=10) -> None:
        self.topic = topic
        self._lock = threading.Lock()
        self._items: list[tuple[float, Any]] = []
        self.subscription = node.create_subscription(msg_type, topic, self._callback, qos)

    def _callback(self, msg) -> None:
        with self._lock:
            self._items.append((time.monotonic(), msg))

    @property
    def messages(self) -> list:
        with self._lock:
            return [m for _, m in self._items]

    @property
    def timed(self) -> list[tuple[float, Any]]:
        with self._lock:
            return list(self._items)

    def count(self) -> int:
        with self._lock:
            return len(self._items)

    def by_stamp(self) -> dict[int, Any]:
        """Last message per header stamp (nanoseconds)."""
        return {msg_key(m): m for m in self.messages if msg_key(m) is not None}

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def wait_for_count(self, count: int, timeout: float) -> bool:
        return wait_until(lambda: self.count() >= count, timeout)

    def wait_for_publisher(self, timeout: float) -> bool:
        return wait_until(lambda: self.subscription.get_publisher_count() > 0, timeout)


# ----------------------------------------------------------------------------------------------
# Messages


def stamp_msg(seconds: float):
    from builtin_interfaces.msg import Time

    ns = round(seconds * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def image_msg(array_hwc: np.ndarray, encoding: str = "rgb8", stamp: float = 0.0, frame_id: str = "camera",
              step: int | None = None, is_bigendian: bool = False):
    """A sensor_msgs/Image from an array already laid out for `encoding` (rows padded to `step`)."""
    from sensor_msgs.msg import Image

    a = np.ascontiguousarray(array_hwc)
    height, width = a.shape[:2]
    row = a.reshape(height, -1).view(np.uint8)
    row_bytes = row.shape[1]
    step = row_bytes if step is None else step
    buf = np.zeros((height, step), dtype=np.uint8)
    buf[:, :row_bytes] = row
    msg = Image()
    msg.header.stamp = stamp_msg(stamp)
    msg.header.frame_id = frame_id
    msg.height, msg.width, msg.encoding = height, width, encoding
    msg.is_bigendian = int(is_bigendian)
    msg.step = step
    msg.data = array.array("B", buf.tobytes())
    return msg


def camera_info_msg(K: np.ndarray, width: int, height: int, stamp: float = 0.0, frame_id: str = "camera"):
    from sensor_msgs.msg import CameraInfo

    msg = CameraInfo()
    msg.header.stamp = stamp_msg(stamp)
    msg.header.frame_id = frame_id
    msg.width, msg.height = int(width), int(height)
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = [float(v) for v in np.asarray(K, dtype=np.float64).reshape(9)]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg.p = [float(v) for v in P.reshape(12)]
    return msg


def message_to_dict(msg: Any) -> Any:
    """A ROS message as nested dicts / lists of plain values (for field-by-field comparison)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {name: message_to_dict(getattr(msg, name)) for name in msg.get_fields_and_field_types()}
    if isinstance(msg, list | tuple):
        return [message_to_dict(v) for v in msg]
    if isinstance(msg, array.array | np.ndarray):
        return [v.item() if hasattr(v, "item") else v for v in msg]
    return msg


# ----------------------------------------------------------------------------------------------
# The node as a separate process


class NodeProcess(node_client.NodeProcess):
    """`python -m motpose_ros.runtime.node --ros-args ...` in its own process, isolated like this one."""

    def __init__(self, params: dict[str, Any] | None = None, log_path: str | Path | None = None,
                 params_file: str | Path | None = None, remaps: dict[str, str] | None = None) -> None:
        super().__init__(params, log_path, params_file, remaps, env=isolate_ros_env(node_process_env()),
                         cwd=REPO)
        self.started = time.monotonic()

    def report(self) -> str:
        """For an assertion message: whether the process still runs (for how long) or its exit code,
        then its log."""
        code = self.process.poll()
        state = (f"running for {time.monotonic() - self.started:.0f} s" if code is None
                 else f"exited with code {code}")
        log = self.log()
        return f"node process {self.pid} {state}; its log ({len(log.splitlines())} lines):\n{log}"


# ----------------------------------------------------------------------------------------------
# Checkpoints, services and a harness around a running node

TINY_MODEL = {"backbone": "resnet18", "d_model": 32, "nheads": 2, "enc_layers": 1, "dec_layers": 1,
              "dim_feedforward": 64, "num_queries": 8, "image_size": [64, 48], "window": 4}
TINY_K = [[80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 1.0]]


def make_tiny_checkpoint(path: str | Path, seed: int = 0, **overrides: Any) -> Path:
    """A randomly initialised tiny MOTPose checkpoint (64x48 input, T=4) with a training camera."""
    import torch

    from motpose_core.checkpoint import save_checkpoint
    from motpose_core.model.config import ModelConfig
    from motpose_core.model.motpose import MOTPose

    cfg = ModelConfig.from_dict({**TINY_MODEL, **overrides})
    torch.manual_seed(seed)
    model = MOTPose(cfg)
    return save_checkpoint(path, model, cfg, {"camera_K": TINY_K, "image_size": list(cfg.image_size)})


def tiny_checkpoint_fixture() -> Callable[..., Path]:
    """A module-scoped `checkpoint` fixture: `make_tiny_checkpoint` in a fresh folder (window 4,
    8 queries); a test module takes it with `checkpoint = tiny_checkpoint_fixture()`."""

    @pytest.fixture(scope="module")
    def checkpoint(tmp_path_factory) -> Path:
        return make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")

    return checkpoint


def ros_client_fixture(node_name: str, scope: str = "module") -> Callable[..., Any]:
    """A `ros` fixture: a `RosTestContext` whose test node is `node_name`, shut down after its
    scope; a test module takes it with `ros = ros_client_fixture("...")`."""

    @pytest.fixture(scope=scope)
    def ros():
        ctx = RosTestContext(node_name)
        yield ctx
        ctx.shutdown()

    return ros


def call_service(node, srv_type, name: str, request, timeout: float = 10.0, retry: bool = True,
                 attempt_s: float = 1.0):
    """Call a service from `node` (spun elsewhere) and return the response, None on timeout.

    The server can drop a response when it has not yet discovered this client's reply reader
    (Fast DDS: "failed to send response (timeout)"); that is likelier on a loaded machine. With
    `retry`, the request is sent again on the same client every `attempt_s` until `timeout`, by
    when discovery has caught up. Only idempotent requests may be retried.
    """
    deadline = time.monotonic() + timeout
    client = node.create_client(srv_type, name)
    try:
        if not client.wait_for_service(timeout_sec=timeout):
            return None
        while True:
            remaining = deadline - time.monotonic()
            future = client.call_async(request)
            if wait_until(future.done, min(attempt_s, remaining) if retry else remaining):
                return future.result()
            client.remove_pending_request(future)
            if not retry or time.monotonic() >= deadline:
                return None
    finally:
        node.destroy_client(client)


def set_parameters(node, target: str, values: dict[str, Any], timeout: float = 10.0):
    """SetParametersResult list for `values` set on node `target` (e.g. '/motpose_node')."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    params = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
    request = SetParameters.Request(parameters=params)
    response = call_service(node, SetParameters, f"{target}/set_parameters", request, timeout)
    return None if response is None else list(response.results)


def get_parameter(node, target: str, name: str, timeout: float = 10.0):
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python

    request = GetParameters.Request(names=[name])
    response = call_service(node, GetParameters, f"{target}/get_parameters", request, timeout)
    return None if response is None else parameter_value_to_python(response.values[0])


LIFECYCLE_GOALS = {"configure": "inactive", "activate": "active", "deactivate": "inactive",
                   "cleanup": "unconfigured"}


def change_state(node, target: str, transition: str, timeout: float = 30.0) -> bool:
    """Trigger a lifecycle transition ('configure', 'activate', 'deactivate', 'cleanup') on `target`.

    A transition is not idempotent, so it is sent once; when its response is lost (see
    `call_service`), success means that `target` reached the transition's goal state.
    """
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    deadline = time.monotonic() + timeout
    transition_id = getattr(Transition, f"TRANSITION_{transition.upper()}")
    request = ChangeState.Request(transition=Transition(id=transition_id))
    response = call_service(node, ChangeState, f"{target}/change_state", request, min(timeout, 5.0),
                            retry=False)
    if response is not None:
        return bool(response.success)
    goal = LIFECYCLE_GOALS[transition]
    left = max(deadline - time.monotonic(), 0.0)
    return wait_until(lambda: lifecycle_state(node, target, 5.0) == goal, left)


def lifecycle_state(node, target: str, timeout: float = 10.0) -> str | None:
    from lifecycle_msgs.srv import GetState

    response = call_service(node, GetState, f"{target}/get_state", GetState.Request(), timeout)
    return None if response is None else response.current_state.label


class NodeHarness:
    """Publishers for the node's inputs and collectors for all its outputs, in one test context."""

    OUTPUTS = ("poses", "detections", "detections_2d", "markers")

    def __init__(self, ctx: RosTestContext, node_name: str = NODE_NAME, reliable_input: bool = False,
                 input_depth: int = 10, image_topic: str = "image") -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image
        from vision_msgs.msg import Detection2DArray, Detection3DArray, LabelInfo
        from visualization_msgs.msg import MarkerArray

        self.ctx, self.node, self.name = ctx, ctx.node, node_name
        reliability = ReliabilityPolicy.RELIABLE if reliable_input else ReliabilityPolicy.BEST_EFFORT
        in_qos = QoSProfile(depth=input_depth, reliability=reliability)
        self.image_pub = self.node.create_publisher(Image, image_topic, in_qos)
        self.compressed_pub = self.node.create_publisher(CompressedImage, f"{image_topic}/compressed", in_qos)
        self.info_pub = self.node.create_publisher(CameraInfo, "camera_info", in_qos)
        out_qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        types = {"poses": PoseArray, "detections": Detection3DArray, "detections_2d": Detection2DArray,
                 "markers": MarkerArray}
        self.out = {k: Collector(self.node, t, f"/{node_name}/{k}", out_qos) for k, t in types.items()}
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.label_info = Collector(self.node, LabelInfo, f"/{node_name}/label_info", latched)
        self.diagnostics = Collector(self.node, DiagnosticArray, "/diagnostics", out_qos)
        self._debug: Collector | None = None
        self._image_type = Image

    def subscribe_debug_image(self) -> Collector:
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        if self._debug is None:
            self._debug = Collector(self.node, self._image_type, f"/{self.name}/debug_image",
                                    QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
        return self._debug

    def collectors(self) -> list[Collector]:
        extra = [self._debug] if self._debug is not None else []
        return [*self.out.values(), self.label_info, self.diagnostics, *extra]

    def wait_ready(self, timeout: float, compressed: bool = False) -> bool:
        """The node is active: it subscribes our image topic and publishes every output to us."""
        pub = self.compressed_pub if compressed else self.image_pub

        def ready() -> bool:
            return (pub.get_subscription_count() > 0 and self.info_pub.get_subscription_count() > 0
                    and all(c.subscription.get_publisher_count() > 0 for c in self.out.values()))

        return wait_until(ready, timeout)

    def clear(self) -> None:
        for c in self.collectors():
            c.clear()

    def send(self, rgb: np.ndarray | None = None, stamp: float = 0.0, frame_id: str = "camera",
             K: np.ndarray | None = None, msg=None) -> int:
        """Publish camera_info (when K is given), then an image (rgb8 from `rgb`, or `msg`).

        Returns the stamp key of the image.
        """
        if K is not None:
            h, w = (rgb.shape[:2] if rgb is not None else (msg.height, msg.width))
            self.info_pub.publish(camera_info_msg(K, w, h, stamp, frame_id))
        if msg is None:
            msg = image_msg(rgb, "rgb8", stamp, frame_id)
        (self.compressed_pub if hasattr(msg, "format") else self.image_pub).publish(msg)
        return stamp_key(msg.header.stamp)

    def outputs_for(self, key: int) -> dict[str, Any] | None:
        """The last message of every output topic with header stamp `key` (ns), None until all arrived.

        The markers of a frame without detections (an empty MarkerArray carries no stamp) are None.
        """
        found = {}
        for name, collector in self.out.items():
            hits = [m for m in collector.messages if msg_key(m) == key]
            found[name] = hits[-1] if hits else None
        if any(found[n] is None for n in ("poses", "detections", "detections_2d")):
            return None
        if found["markers"] is None and found["detections"].detections:
            return None
        return found

    def wait_outputs(self, key: int, timeout: float) -> dict[str, Any] | None:
        result: dict[str, Any] = {}

        def arrived() -> bool:
            got = self.outputs_for(key)
            if got is not None:
                result.update(got)
            return got is not None

        return result if wait_until(arrived, timeout) else None

    def send_and_wait(self, rgb: np.ndarray, stamp: float, frame_id: str = "camera",
                      K: np.ndarray | None = None, timeout: float = 10.0,
                      tries: int = 2) -> dict[str, Any] | None:
        """Send one frame and wait for all its outputs (resent once: best effort may lose a frame)."""
        for _ in range(tries):
            got = self.wait_outputs(self.send(rgb, stamp, frame_id, K), timeout)
            if got is not None:
                return got
        return None

    def graph(self) -> str:
        """For an assertion message: the nodes this client has discovered and the match counts of
        its publishers and output subscriptions."""
        names = sorted(f"{ns.rstrip('/')}/{name}" for name, ns in self.node.get_node_names_and_namespaces())
        pubs = {p.topic_name: p.get_subscription_count() for p in (self.image_pub, self.compressed_pub,
                                                                   self.info_pub)}
        outs = {c.subscription.topic_name: c.subscription.get_publisher_count() for c in self.out.values()}
        return f"discovered nodes: {names}; subscribers of our inputs: {pubs}; publishers of outputs: {outs}"

    def close(self) -> None:
        for c in self.collectors():
            self.node.destroy_subscription(c.subscription)
        for pub in (self.image_pub, self.compressed_pub, self.info_pub):
            self.node.destroy_publisher(pub)


def foreign_bag(path: Path, encoding: str = "bgr8", with_info: bool = True, frames: int = 4) -> Path:
    """A sqlite3 rosbag2 bag with other topic names, raw images and no ground truth."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from motpose_ros.offline.bag.typestore import typestore

    ts = typestore()
    T = ts.types
    rng = np.random.default_rng(1)
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        img_c = w.add_connection("/cam/image", "sensor_msgs/msg/Image", typestore=ts)
        info_c = (
            w.add_connection("/cam/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
            if with_info
            else None
        )
        for i in range(frames):
            stamp = T["builtin_interfaces/msg/Time"](sec=100, nanosec=i * 66_666_667)
            header = T["std_msgs/msg/Header"](stamp=stamp, frame_id="cam_optical")
            pixels = rng.integers(0, 256, (40, 56, 3), dtype=np.uint8)
            msg = T["sensor_msgs/msg/Image"](
                header=header,
                height=40,
                width=56,
                encoding=encoding,
                is_bigendian=0,
                step=56 * 3,
                data=pixels.reshape(-1),
            )
            t = 100 * 10**9 + i * 66_666_667
            w.write(img_c, t, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
            if info_c is not None:
                roi = T["sensor_msgs/msg/RegionOfInterest"](
                    x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
                )
                info = T["sensor_msgs/msg/CameraInfo"](
                    header=header,
                    height=40,
                    width=56,
                    distortion_model="plumb_bob",
                    d=np.zeros(5),
                    k=np.array([70.0, 0, 27.5, 0, 70.0, 19.5, 0, 0, 1]),
                    r=np.eye(3).reshape(9),
                    p=np.array([70.0, 0, 27.5, 0, 0, 70.0, 19.5, 0, 0, 0, 1, 0]),
                    binning_x=0,
                    binning_y=0,
                    roi=roi,
                )
                w.write(info_c, t, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
    return path
