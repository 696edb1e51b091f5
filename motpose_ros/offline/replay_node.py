"""The node side of `motpose replay --through-node`: the node's output topics, the DDS domain of the
replay, and `NodeRunner`, which starts the real node (`motpose_ros.offline.node_client`) in lossless mode
with reliable QoS, publishes a bag's frames to it (camera_info before each image, at most
MAX_IN_FLIGHT frames ahead of its outputs) and records what it publishes.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from motpose_ros.offline.bag.frames import BagInput, InputFrame, rclpy_type
from motpose_ros.offline.bag.reader import image_base
from motpose_ros.offline.bag.typestore import DETECTION_2D_ARRAY, DETECTION_3D_ARRAY
from motpose_ros.offline.environment import LOCAL_DISCOVERY, set_environ
from motpose_ros.offline.node_client import NodeProcess, RosClient, private_domain_id

if TYPE_CHECKING:
    from motpose_ros.runtime.params import NodeParams

NODE_NAME = "motpose"  # the node runs under this name, so its `~/x` outputs are /motpose/x
PER_FRAME_OUTPUTS: dict[str, str] = {  # published once per processed image, in this order
    "poses": "geometry_msgs/msg/PoseArray",
    "detections": DETECTION_3D_ARRAY,
    "detections_2d": DETECTION_2D_ARRAY,
    "markers": "visualization_msgs/msg/MarkerArray",
}
DEBUG_IMAGE = ("debug_image", "sensor_msgs/msg/Image")
LABEL_INFO = ("label_info", "vision_msgs/msg/LabelInfo")
NODE_START_TIMEOUT_S = 120.0
FRAME_TIMEOUT_S = 120.0
MAX_IN_FLIGHT = 4


class ReplayError(RuntimeError):
    """The replay could not run (bag, checkpoint or node problem); the message says which."""


def output_topic(name: str) -> str:
    """The topic of the replayed node's output `name`."""
    return f"/{NODE_NAME}/{name}"


PRIVATE_DOMAIN = -1  # replay(domain_id=PRIVATE_DOMAIN): a private, localhost-only domain


def environment_domain_id() -> int:
    """The environment's ROS_DOMAIN_ID (0 when unset or not a number, as rmw does)."""
    try:
        return int(os.environ.get("ROS_DOMAIN_ID", "0"))
    except ValueError:
        return 0


class NodeRunner:
    """`python -m motpose_ros.runtime.node` as a subprocess plus an rclpy client that feeds it and records.

    All waits are bounded; the node's log goes to a file quoted in errors.
    """

    def __init__(self, params: NodeParams, debug_image: bool, inp: BagInput, domain_id: int, log_path: Path,
                 local_only: bool = True) -> None:
        self.params, self.inp, self.domain_id, self.log_path = params, inp, domain_id, log_path
        self.local_only = local_only  # localhost-only discovery (a private domain)
        self.outputs = dict(PER_FRAME_OUTPUTS)
        if debug_image:
            self.outputs[DEBUG_IMAGE[0]] = DEBUG_IMAGE[1]
        self._lock = threading.Lock()
        self._received: dict[str, list[bytes]] = {name: [] for name in [*self.outputs, LABEL_INFO[0]]}
        self._recv_times: list[float] = []
        self.process: NodeProcess | None = None
        self.client: RosClient | None = None

    def _params(self) -> dict[str, object]:
        p = self.params
        params: dict[str, object] = {
            "checkpoint": p.checkpoint,
            "device": p.device,
            "score_threshold": p.score_threshold,
            "duplicate_iou": p.duplicate_iou,
            "pose_source": p.pose_source,
            "precision": p.precision,
            "lossless": True,
            "qos_reliability": "reliable",
            "qos_depth": p.qos_depth,
            "compressed": self.inp.compressed,
            "autostart": True,
        }
        if p.catalog:
            params["catalog"] = p.catalog
        if p.known_objects:
            params["known_objects"] = list(p.known_objects)
        return params

    def _remaps(self) -> dict[str, str]:
        remaps = {"__node": NODE_NAME, "image": image_base(self.inp.image.name)}
        if self.inp.camera_info is not None:
            remaps["camera_info"] = self.inp.camera_info.name
        return remaps

    def _fail(self, what: str) -> ReplayError:
        return ReplayError(f"{what}\nnode log ({self.log_path}):\n{self.process.log_tail()}")

    def __enter__(self) -> NodeRunner:
        # this process's participant joins the node's domain; __exit__ restores the environment
        self._saved_env = set_environ({"ROS_DOMAIN_ID": str(self.domain_id),
                                       **(LOCAL_DISCOVERY if self.local_only else {})})
        try:
            self.process = NodeProcess(self._params(), self.log_path, remaps=self._remaps())
            self.client = RosClient("motpose_replay", self.domain_id)
            self._create_endpoints()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _create_endpoints(self) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        reliable = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE
        )
        latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        node = self.client.node
        self.subs = []
        for name, msgtype in [*self.outputs.items(), LABEL_INFO]:
            qos = latched if name == LABEL_INFO[0] else reliable
            self.subs.append(
                node.create_subscription(
                    rclpy_type(msgtype), output_topic(name), self._recorder(name), qos, raw=True
                )
            )
        self.image_pub = node.create_publisher(
            rclpy_type(self.inp.image.msgtype), self.inp.image.name, reliable
        )
        self.info_pub = None
        if self.inp.camera_info is not None:
            self.info_pub = node.create_publisher(
                rclpy_type(self.inp.camera_info.msgtype), self.inp.camera_info.name, reliable
            )

    def _recorder(self, name: str) -> Callable[[bytes], None]:
        def callback(data: bytes) -> None:
            with self._lock:
                self._received[name].append(bytes(data))
                if name == "detections":
                    self._recv_times.append(time.perf_counter())

        return callback

    def count(self, name: str) -> int:
        with self._lock:
            return len(self._received[name])

    def _wait(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            error = self.client.spin_error
            if error is not None:
                raise self._fail(f"receiving the node's outputs failed while {what}: "
                                 f"{type(error).__name__}: {error}")
            if not self.process.alive():
                raise self._fail(f"the node exited (code {self.process.process.returncode}) while {what}")
            if time.monotonic() > deadline:
                raise self._fail(f"timed out after {timeout:.0f} s {what}")
            time.sleep(0.005)

    def wait_ready(self) -> None:
        """The node is active (latched label_info seen) and every endpoint is matched."""

        def ready() -> bool:
            pubs = [self.image_pub] + ([self.info_pub] if self.info_pub else [])
            return (
                self.count(LABEL_INFO[0]) > 0
                and all(p.get_subscription_count() > 0 for p in pubs)
                and all(s.get_publisher_count() > 0 for s in self.subs)
            )

        self._wait(ready, NODE_START_TIMEOUT_S, "waiting for the node to start")

    def send(self, frame: InputFrame, sent: int) -> float:
        """Publish one frame (its camera_info first) once fewer than MAX_IN_FLIGHT are pending."""
        self._wait(
            lambda: sent - self.count("detections") < MAX_IN_FLIGHT,
            FRAME_TIMEOUT_S,
            f"waiting for the node's output on frame {sent - MAX_IN_FLIGHT}",
        )
        if self.info_pub is not None and frame.camera_info is not None:
            self.info_pub.publish(frame.camera_info[0].data)
        self.image_pub.publish(frame.message.data)
        return time.perf_counter()

    def finish(self, sent: int) -> None:
        """Wait until every per-frame output of every sent frame has arrived."""
        self._wait(
            lambda: all(self.count(n) >= sent for n in self.outputs),
            FRAME_TIMEOUT_S,
            "waiting for the node's last outputs",
        )

    def take(self, name: str, index: int) -> bytes:
        with self._lock:
            return self._received[name][index]

    def pop(self, name: str, index: int) -> bytes:
        """`take`, then forget the message's bytes (its place stays counted)."""
        with self._lock:
            data, self._received[name][index] = self._received[name][index], b""
            return data

    def receive_time(self, index: int) -> float | None:
        with self._lock:
            return self._recv_times[index] if index < len(self._recv_times) else None

    def __exit__(self, *exc: object) -> None:
        if self.client is not None:
            self.client.shutdown()
        if self.process is not None:
            self.process.stop(15.0)
        set_environ(getattr(self, "_saved_env", {}))


def node_domain(domain_id: int | None) -> tuple[int, bool]:
    """(domain, localhost-only) of a through-node replay: None = the environment's ROS_DOMAIN_ID with
    its discovery settings, PRIVATE_DOMAIN = a private localhost-only domain, else that domain."""
    if domain_id == PRIVATE_DOMAIN:
        return private_domain_id(), True
    return (environment_domain_id() if domain_id is None else domain_id), False
