"""`motpose replay <bag>`: run the model over every image of a rosbag2 bag, write a result bag and a
BOP results CSV, and print the evaluation metrics when the bag carries ground truth.

Any rosbag2 bag (MCAP or sqlite3) with a sensor_msgs Image or CompressedImage topic works; the
image and camera_info topics are found automatically when unambiguous (`--topic`,
`--camera-info-topic` otherwise). Without camera_info the node's fallback (the checkpoint's
training camera) is used, with a warning.

Two modes give the same outputs:
- direct (default): the node's per-frame processing (`motpose_ros.pipeline.FramePipeline`: K ->
  temporal reset -> StreamingPredictor -> Tracker -> messages) runs in this process;
- `--through-node`: the real node runs as a subprocess in lossless mode with reliable QoS on the
  environment's ROS_DOMAIN_ID (its topics visible to `ros2 topic echo` beside it), or with
  `--private-domain` on a private, localhost-only one; the bag's messages are published to it
  (camera_info before each image, a bounded number of frames in flight) and what it publishes is
  recorded.
The result bag holds every input topic plus the node's outputs under the node's topic names
(`/motpose/poses`, `/motpose/detections`, `/motpose/detections_2d`, `/motpose/markers`,
`/motpose/label_info`, and `/motpose/debug_image` with `--debug-image`); the i-th output of a topic
is logged at the log time of the i-th processed image. The result bag and the CSV are written
completely or not at all.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import queue
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from tqdm import tqdm

from motpose_core.catalog import CatalogError, ObjectCatalog, load_catalog
from motpose_core.data.types import Frame, Sequence
from motpose_ros.bag.convert import META_PREFIX, annotations_from_msgs, frame_im_id
from motpose_ros.bag.reader import (
    GROUND_TRUTH_2D_TOPIC,
    GROUND_TRUTH_TOPIC,
    BagError,
    BagMessage,
    BagReader,
    Topic,
    image_base,
    select_camera_info_topic,
    select_image_topic,
)
from motpose_ros.bag.typestore import COMPRESSED_IMAGE, DETECTION_2D_ARRAY, DETECTION_3D_ARRAY
from motpose_ros.bag.writer import AtomicBagWriter, OutputExistsError, check_destination, temp_sibling
from motpose_ros.environment import LOCAL_DISCOVERY, set_environ
from motpose_ros.node_client import NodeProcess, RosClient, private_domain_id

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
    return f"/{NODE_NAME}/{name}"


@dataclass
class ReplaySettings:
    """What the model and the node are run with (the node gets the same values as parameters)."""

    checkpoint: Path
    catalog: Path | None = None
    device: str = "cpu"
    score_threshold: float = 0.5
    pose_source: str = "regressed"
    known_objects: tuple[str, ...] = ()
    debug_image: bool = False
    precision: str = "auto"

    def node_params(self):
        from motpose_ros.params import NodeParams

        return NodeParams(
            checkpoint=str(self.checkpoint),
            catalog=str(self.catalog or ""),
            device=self.device,
            score_threshold=self.score_threshold,
            pose_source=self.pose_source,
            known_objects=tuple(self.known_objects),
            precision=self.precision,
            lossless=True,
            qos_reliability="reliable",
            qos_depth=100,
        )


@dataclass
class ReplayResult:
    """What a replay wrote and measured."""

    out: Path
    csv: Path
    frames: int
    skipped: int
    detections: int
    seconds: float
    fps: float
    metrics: dict | None = None
    warnings: list[str] = field(default_factory=list)
    model_seconds: float | None = None  # direct mode: time in the model's steps within `seconds`


# ---- the input ----------------------------------------------------------------------------------


@dataclass
class BagInput:
    """The selected topics of a bag and its small per-stamp side data (camera_info, ground truth)."""

    path: Path
    image: Topic
    camera_info: Topic | None
    camera_infos: list[BagMessage]
    gt3d: dict[int, object]
    gt2d: dict[int, object]
    custom: dict[str, str]

    @property
    def compressed(self) -> bool:
        return self.image.msgtype == COMPRESSED_IMAGE


def _header_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def scan_bag(bag: BagReader, topic: str | None, camera_info_topic: str | None) -> BagInput:
    """Select the topics and read camera_info and ground truth (keyed by header stamp)."""
    image = select_image_topic(bag, topic)
    if image.count == 0:
        raise BagError(f"{bag.path}: image topic {image.name} has no messages")
    info = select_camera_info_topic(bag, image.name, camera_info_topic)
    side = [
        t
        for t in ([info.name] if info else []) + [GROUND_TRUTH_TOPIC, GROUND_TRUTH_2D_TOPIC]
        if t in bag.topics
    ]
    infos: list[BagMessage] = []
    gt3d: dict[int, object] = {}
    gt2d: dict[int, object] = {}
    for m in bag.messages(side) if side else ():
        if info is not None and m.topic == info.name:
            infos.append(m)
        elif m.msgtype in (DETECTION_3D_ARRAY, DETECTION_2D_ARRAY):
            msg = bag.deserialize(m)
            (gt3d if m.topic == GROUND_TRUTH_TOPIC else gt2d)[_header_ns(msg)] = msg
    return BagInput(bag.path, image, info, infos, gt3d, gt2d, dict(bag.custom_data))


def _rclpy_type(msgtype: str):
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


class CameraInfoIndex:
    """The camera_info to use for an image: same header stamp, else the latest one before, else the first."""

    def __init__(self, infos: list[BagMessage]) -> None:
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import CameraInfo

        decoded = [(m, deserialize_message(m.data, CameraInfo)) for m in infos]
        decoded.sort(key=lambda x: _header_ns(x[1]))
        self._stamps = [_header_ns(msg) for _, msg in decoded]
        self._items = decoded

    def lookup(self, stamp: int) -> tuple[BagMessage, Any] | None:
        if not self._items:
            return None
        k = int(np.searchsorted(self._stamps, stamp, side="right")) - 1
        return self._items[max(k, 0)]


@dataclass
class InputFrame:
    index: int
    timestamp: int  # log time (ns)
    message: BagMessage
    msg: Any  # rclpy Image / CompressedImage
    rgb: np.ndarray
    camera_info: tuple[BagMessage, Any] | None


def iter_frames(bag: BagReader, inp: BagInput, skipped: list[str]) -> Iterator[InputFrame]:
    """Decoded images in log order; undecodable ones are skipped (as the node does) and noted.

    The first image must decode: a bag whose encoding we cannot read raises BagError at once.
    """
    from rclpy.serialization import deserialize_message

    from motpose_ros.image_conversion import ImageConversionError, compressed_to_rgb, image_to_rgb

    cls = _rclpy_type(inp.image.msgtype)
    infos = CameraInfoIndex(inp.camera_infos)
    decode = compressed_to_rgb if inp.compressed else image_to_rgb
    index = 0
    for m in bag.messages([inp.image.name]):
        try:
            msg = deserialize_message(m.data, cls)
        except Exception as exc:
            raise BagError(
                f"{inp.path}: message on {m.topic} at {m.timestamp} ns is not a valid "
                f"{inp.image.msgtype} ({exc})"
            ) from exc
        try:
            rgb = decode(msg)
        except ImageConversionError as exc:
            if index == 0 and not skipped:
                raise BagError(f"{inp.path}: cannot read the images on {m.topic}: {exc}") from exc
            skipped.append(f"image at {m.timestamp} ns skipped: {exc}")
            continue
        yield InputFrame(index, m.timestamp, m, msg, rgb, infos.lookup(_header_ns(msg)))
        index += 1


T = TypeVar("T")


def prefetched(items: Iterator[T], depth: int = 2) -> Iterator[T]:
    """`items` produced by a background thread up to `depth` ahead of the consumer, so reading and
    decoding the next frame overlap the model's work on this one (its kernels release the GIL).
    An exception in the producer is raised here; leaving the loop early stops the producer."""
    buffer: queue.Queue[tuple[bool, Any]] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(entry: tuple[bool, Any]) -> bool:
        while not stop.is_set():
            try:
                buffer.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((True, item)):
                    return
            put((False, None))
        except BaseException as exc:  # handed to the consumer, raised there
            put((False, exc))

    worker = threading.Thread(target=produce, name="replay-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            is_item, value = buffer.get()
            if is_item:
                yield value
            elif value is None:
                return
            else:
                raise value
    finally:
        stop.set()
        worker.join()


# ---- through-node mode -----------------------------------------------------------------------------


PRIVATE_DOMAIN = -1  # replay(domain_id=PRIVATE_DOMAIN): a private, localhost-only domain


def environment_domain_id() -> int:
    """The environment's ROS_DOMAIN_ID (0 when unset or not a number, as rmw does)."""
    try:
        return int(os.environ.get("ROS_DOMAIN_ID", "0"))
    except ValueError:
        return 0


class NodeRunner:
    """`python -m motpose_ros.node` as a subprocess plus an rclpy client that feeds it and records.

    All waits are bounded; the node's log goes to a file quoted in errors.
    """

    def __init__(self, settings: ReplaySettings, inp: BagInput, domain_id: int, log_path: Path,
                 local_only: bool = True) -> None:
        self.settings, self.inp, self.domain_id, self.log_path = settings, inp, domain_id, log_path
        self.local_only = local_only  # localhost-only discovery (a private domain)
        self.outputs = dict(PER_FRAME_OUTPUTS)
        if settings.debug_image:
            self.outputs[DEBUG_IMAGE[0]] = DEBUG_IMAGE[1]
        self._lock = threading.Lock()
        self._received: dict[str, list[bytes]] = {name: [] for name in [*self.outputs, LABEL_INFO[0]]}
        self._recv_times: list[float] = []
        self.process: NodeProcess | None = None
        self.client: RosClient | None = None

    def _params(self) -> dict[str, object]:
        p, s = self.settings.node_params(), self.settings
        params: dict[str, object] = {
            "checkpoint": p.checkpoint,
            "device": p.device,
            "score_threshold": p.score_threshold,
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
        if s.known_objects:
            params["known_objects"] = list(s.known_objects)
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
                    _rclpy_type(msgtype), output_topic(name), self._recorder(name), qos, raw=True
                )
            )
        self.image_pub = node.create_publisher(
            _rclpy_type(self.inp.image.msgtype), self.inp.image.name, reliable
        )
        self.info_pub = None
        if self.inp.camera_info is not None:
            self.info_pub = node.create_publisher(
                _rclpy_type(self.inp.camera_info.msgtype), self.inp.camera_info.name, reliable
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


# ---- results -------------------------------------------------------------------------------------


def frame_keys(inp: BagInput, stamp: int, index: int) -> tuple[str, int, int]:
    """(split, scene_id, im_id) of an image: from the metadata our converter writes, else the index."""
    c = inp.custom
    split = c.get(f"{META_PREFIX}split", inp.path.name)
    try:
        scene_id = int(c.get(f"{META_PREFIX}scene_id", "0"))
        fps, start = float(c[f"{META_PREFIX}fps"]), int(c[f"{META_PREFIX}start_ns"])
        return split, scene_id, frame_im_id(stamp, fps, start)
    except (KeyError, ValueError):
        return split, 0, index


def predictions_from_msgs(det3d, det2d, catalog: ObjectCatalog, seconds: float) -> list:
    """Predictions (pose, score, box) rebuilt from the node's Detection3DArray and Detection2DArray."""
    from motpose_core.eval.prediction import Prediction
    from motpose_ros.messages import detection_from_msg

    boxes = {}
    for d in det2d.detections if det2d is not None else ():
        cx, cy, w, h = d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y
        boxes[d.id] = np.array([cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0])
    out = []
    for det in det3d.detections:
        pose = detection_from_msg(det, catalog)
        if pose is not None:
            out.append(Prediction(pose.obj_id, pose.score, pose.R, pose.t, boxes.get(det.id), float(seconds)))
    return out


class Results:
    """Collects, per processed image, its key, the ground truth and the predictions."""

    def __init__(self, inp: BagInput, catalog: ObjectCatalog) -> None:
        self.inp, self.catalog = inp, catalog
        self.predictions: dict[tuple[str, int, int], list] = {}
        self.frames: list[Frame] = []
        self.split = ""
        self.scene_id = 0

    def add(self, frame: InputFrame, K: np.ndarray, det3d, det2d, seconds: float) -> int:
        stamp = _header_ns(frame.msg)
        key = frame_keys(self.inp, stamp, frame.index)
        self.split, self.scene_id = key[0], key[1]
        preds = predictions_from_msgs(det3d, det2d, self.catalog, seconds)
        self.predictions[key] = preds
        gt = self.inp.gt3d.get(stamp)
        if gt is not None:
            objects = annotations_from_msgs(gt, self.inp.gt2d.get(stamp), self.catalog)
            size = (int(frame.rgb.shape[1]), int(frame.rgb.shape[0]))
            self.frames.append(Frame(key[1], key[2], self.inp.path, np.asarray(K), size, objects=objects))
        return len(preds)

    def write_csv(self, path: Path) -> None:
        from motpose_core.eval.results_csv import write_results_csv

        write_results_csv(path, {(k[1], k[2]): v for k, v in self.predictions.items()})

    def evaluate(self, skip_first: int, score_threshold: float) -> dict | None:
        if not self.frames:
            return None
        from motpose_core.eval.evaluator import evaluate_predictions

        seq = Sequence(self.inp.path, self.split, self.scene_id, self.frames)
        return evaluate_predictions(
            [seq], self.predictions, self.catalog, skip_first=skip_first, score_threshold=score_threshold
        )


# ---- the replay ----------------------------------------------------------------------------------


def _copy_inputs(bag: BagReader, writer: AtomicBagWriter) -> None:
    for topic in bag.topics.values():
        writer.add_topic(topic.name, topic.msgtype, topic.msgdef, topic.digest)
    for m in bag.messages():
        writer.write(m.topic, m.timestamp, m.data)


def _register_outputs(writer: AtomicBagWriter, debug_image: bool) -> dict[str, str]:
    outputs = dict(PER_FRAME_OUTPUTS)
    if debug_image:
        outputs[DEBUG_IMAGE[0]] = DEBUG_IMAGE[1]
    for name, msgtype in [*outputs.items(), LABEL_INFO]:
        writer.add_topic(output_topic(name), msgtype)
    return outputs


def default_outputs(bag: Path, out: Path | None, csv: Path | None) -> tuple[Path, Path]:
    bag = Path(bag)
    base = bag.parent if bag.is_file() else bag
    out = Path(out) if out is not None else base.with_name(f"{base.name}_replay")
    csv = Path(csv) if csv is not None else out.with_name(f"{out.name}.csv")
    return out, csv


def replay(
    bag_path: str | Path,
    settings: ReplaySettings,
    out: str | Path | None = None,
    csv: str | Path | None = None,
    through_node: bool = False,
    topic: str | None = None,
    camera_info_topic: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    domain_id: int | None = None,
    log: Callable[[str], None] = print,
) -> ReplayResult:
    """Run the model over every image of `bag_path`; see the module docstring."""
    out_path, csv_path = default_outputs(Path(bag_path), out and Path(out), csv and Path(csv))
    check_destination(out_path, overwrite)
    check_destination(csv_path, overwrite)
    try:
        catalog = load_catalog(settings.catalog)
    except CatalogError as exc:
        raise ReplayError(str(exc)) from exc
    notes: list[str] = []
    with BagReader(bag_path) as bag:
        inp = scan_bag(bag, topic, camera_info_topic)
        if inp.camera_info is None:
            notes.append(
                f"warning: {bag.path} has no camera_info topic: using the checkpoint's training camera"
            )
            log(notes[-1])
        tmp_csv = temp_sibling(csv_path)
        try:
            with AtomicBagWriter(out_path, overwrite=overwrite) as writer:
                _copy_inputs(bag, writer)
                outputs = _register_outputs(writer, settings.debug_image)
                run = _run_through_node if through_node else _run_direct
                results, frames, skipped, seconds, window, model_seconds = run(
                    bag, inp, settings, catalog, writer, outputs, progress, domain_id, out_path
                )
                if frames == 0:
                    raise BagError(f"{bag.path}: no image on {inp.image.name} could be decoded")
                results.write_csv(tmp_csv)
            os.replace(tmp_csv, csv_path)
        finally:
            tmp_csv.unlink(missing_ok=True)
    for note in skipped:
        notes.append(f"warning: {note}")
        log(notes[-1])
    metrics = results.evaluate(max(window - 1, 0), settings.score_threshold)
    detections = sum(len(v) for v in results.predictions.values())
    return ReplayResult(
        out_path,
        csv_path,
        frames,
        len(skipped),
        detections,
        seconds,
        frames / seconds if seconds > 0 else 0.0,
        metrics,
        notes,
        model_seconds,
    )


def _bar(inp: BagInput, progress: bool, mode: str):
    return tqdm(total=inp.image.count, desc=f"replay ({mode})", unit="frame", disable=not progress)


def _run_direct(bag, inp, settings, catalog, writer, outputs, progress, domain_id, out_path):
    """The node's per-frame processing (`FramePipeline`) in this process, with the node's parameters."""
    from motpose_ros import messages
    from motpose_ros.image_conversion import ImageConversionError
    from motpose_ros.pipeline import FramePipeline

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pipeline = FramePipeline(settings.node_params(), catalog)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    results = Results(inp, catalog)
    skipped: list[str] = []
    frames, model_ms = 0, 0.0
    t_start = time.perf_counter()
    with _bar(inp, progress, "direct") as bar:
        for frame in prefetched(iter_frames(bag, inp, skipped)):
            if frame.camera_info is not None:
                with contextlib.suppress(ImageConversionError):  # the node skips it too
                    pipeline.set_camera_info(frame.camera_info[1])
            if frames == 0:
                label = messages.label_info(catalog, _label_header(frame.msg), settings.score_threshold)
                _write_label_info(writer, label, frame.timestamp)
            t0 = time.perf_counter()
            result = pipeline.process(frame.msg.header, frame.rgb, list(outputs))
            seconds = time.perf_counter() - t0
            msgs = result.messages
            _write_outputs(writer, outputs, {k: _serialize(v) for k, v in msgs.items()}, frame.timestamp)
            results.add(frame, result.K, msgs["detections"], msgs["detections_2d"], seconds)
            model_ms += result.model_ms
            frames += 1
            bar.update(1)
    return results, frames, skipped, time.perf_counter() - t_start, pipeline.window, model_ms / 1e3


def _label_header(image_msg):
    from std_msgs.msg import Header

    header = Header(frame_id="")
    header.stamp = image_msg.header.stamp
    return header


def _serialize(msg) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def _write_label_info(writer: AtomicBagWriter, msg, timestamp: int) -> None:
    writer.write(output_topic(LABEL_INFO[0]), timestamp, msg if isinstance(msg, bytes) else _serialize(msg))


def _write_outputs(
    writer: AtomicBagWriter, outputs: dict[str, str], data: dict[str, bytes], timestamp: int
) -> None:
    for name in outputs:
        writer.write(output_topic(name), timestamp, data[name])


def _domain(domain_id: int | None) -> tuple[int, bool]:
    """(domain, localhost-only) of a through-node replay: None = the environment's ROS_DOMAIN_ID with
    its discovery settings, PRIVATE_DOMAIN = a private localhost-only domain, else that domain."""
    if domain_id == PRIVATE_DOMAIN:
        return private_domain_id(), True
    return (environment_domain_id() if domain_id is None else domain_id), False


def _run_through_node(bag, inp, settings, catalog, writer, outputs, progress, domain_id, out_path):
    from rclpy.serialization import deserialize_message
    from vision_msgs.msg import Detection2DArray, Detection3DArray

    from motpose_ros.pipeline import K_for_size

    cfg, fallback = _checkpoint_camera(settings.checkpoint)
    results = Results(inp, catalog)
    skipped: list[str] = []
    log_path = out_path.with_name(f".{out_path.name}.node.log")
    pending: dict[int, tuple[InputFrame, float]] = {}  # sent, outputs not written yet
    written = 0
    frames = 0
    camera = None

    def drain(runner: NodeRunner) -> None:
        nonlocal written
        ready = min(runner.count(n) for n in outputs)
        for i in range(written, min(ready, frames)):
            frame, sent_at = pending.pop(i)
            data = {n: runner.pop(n, i) for n in outputs}
            _write_outputs(writer, outputs, data, frame.timestamp)
            det3 = deserialize_message(data["detections"], Detection3DArray)
            det2 = deserialize_message(data["detections_2d"], Detection2DArray)
            received = runner.receive_time(i)
            K_cam, size = frame_camera[i]
            results.add(
                frame,
                K_for_size(K_cam, size, (frame.rgb.shape[1], frame.rgb.shape[0])),
                det3,
                det2,
                (received - sent_at) if received is not None else -1.0,
            )
            written = i + 1

    frame_camera: list[tuple[np.ndarray, tuple[int, int]]] = []
    domain, local_only = _domain(domain_id)
    try:
        with (
            NodeRunner(settings, inp, domain, log_path, local_only) as runner,
            _bar(inp, progress, "through node") as bar,
        ):
            runner.wait_ready()
            label = runner.take(LABEL_INFO[0], -1)
            first = True
            t_start = time.perf_counter()
            for frame in iter_frames(bag, inp, skipped):
                if first:
                    _write_label_info(writer, label, frame.timestamp)
                    first = False
                if frame.camera_info is not None:
                    camera = _camera_of(frame.camera_info[1]) or camera
                frame_camera.append(camera or fallback)
                pending[frames] = (frame, runner.send(frame, frames))
                frames += 1
                drain(runner)
                bar.update(1)
            runner.finish(frames)
            drain(runner)
            seconds = time.perf_counter() - t_start
        log_path.unlink(missing_ok=True)
    except ReplayError:
        raise
    except BaseException:
        log_path.unlink(missing_ok=True)
        raise
    return results, frames, skipped, seconds, cfg.window if cfg.temporal_fusion else 1, None


def _camera_of(msg) -> tuple[np.ndarray, tuple[int, int]] | None:
    from motpose_ros.image_conversion import ImageConversionError
    from motpose_ros.pipeline import camera_from_info

    try:
        return camera_from_info(msg)
    except ImageConversionError:
        return None


def _checkpoint_camera(checkpoint: Path):
    """(model config, fallback camera) of a checkpoint, without building the model."""
    from motpose_core.checkpoint import CheckpointError, read_checkpoint
    from motpose_ros.pipeline import fallback_camera

    try:
        _, cfg, extra = read_checkpoint(checkpoint)
    except CheckpointError as exc:
        raise ReplayError(str(exc)) from exc
    return cfg, fallback_camera(cfg, extra)


# ---- benchmark -----------------------------------------------------------------------------------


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
    import torch

    from motpose_core.checkpoint import load_checkpoint
    from motpose_core.model.streaming import StreamingPredictor
    from motpose_ros.pipeline import K_for_size, fallback_camera

    settings = ReplaySettings(Path(checkpoint), device=device, precision=precision)
    catalog = load_catalog()
    with BagReader(bag) as reader:
        inp = scan_bag(reader, None, None)
        frames = list(iter_frames(reader, inp, []))
    model, cfg, extra = load_checkpoint(checkpoint, device)
    predictor = StreamingPredictor(model, catalog, device, settings.score_threshold, precision=precision)
    K0, size0 = fallback_camera(cfg, extra)
    inputs = []
    for f in frames:
        camera = _camera_of(f.camera_info[1]) if f.camera_info is not None else None
        K, size = camera or (K0, size0)
        inputs.append((f.rgb, K_for_size(K, size, (f.rgb.shape[1], f.rgb.shape[0]))))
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
        "frames": len(frames),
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


# ---- command line --------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from motpose_ros.params import PRECISIONS

    parser.add_argument("bag", type=Path, help="a rosbag2 bag (folder or .mcap / .db3 file)")
    parser.add_argument("--checkpoint", type=Path,
                        help="MOTPose checkpoint (.pt; default: the shipped models/motpose_lite.pt)")
    parser.add_argument("--out", type=Path, help="result bag (default <bag>_replay next to the bag)")
    parser.add_argument("--csv", type=Path, help="BOP results CSV (default <result bag>.csv)")
    parser.add_argument(
        "--through-node",
        action="store_true",
        help="run the real motpose_node as a subprocess and record what it publishes",
    )
    parser.add_argument("--topic", help="image topic (default: the only Image / CompressedImage topic)")
    parser.add_argument("--camera-info-topic", help="camera_info topic (default: found automatically)")
    parser.add_argument("--catalog", type=Path, help="object catalogue YAML")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS,
                        help="compute precision (auto: bf16 where the CPU / GPU has bf16 units, else fp32)")
    parser.add_argument("--score-threshold", type=float, default=0.5)
    parser.add_argument("--pose-source", default="regressed", choices=("regressed", "pnp"))
    parser.add_argument(
        "--known-objects", nargs="*", default=[], help="informed detection: object names / ids"
    )
    parser.add_argument("--debug-image", action="store_true", help="also record the node's debug overlay")
    parser.add_argument("--domain-id", type=int,
                        help="DDS domain for --through-node (default: the environment's ROS_DOMAIN_ID)")
    parser.add_argument("--private-domain", action="store_true",
                        help="--through-node on a private, localhost-only DDS domain")
    parser.add_argument("--overwrite", action="store_true", help="replace existing result files")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--measure",
        type=Path,
        metavar="JSON",
        help="instead: benchmark direct replay vs the model's rate and write JSON",
    )


def run(args: argparse.Namespace) -> int:
    from motpose_core.checkpoint import CheckpointError
    from motpose_ros.params import ParamError
    from motpose_ros.pipeline import shipped_checkpoint

    try:
        args.checkpoint = args.checkpoint or shipped_checkpoint()
    except ValueError as exc:
        print(f"motpose replay: error: {exc}", file=sys.stderr)
        return 1
    try:
        if args.measure is not None:
            from motpose_core.eval.report import write_json

            result = measure_replay(
                args.bag, args.checkpoint, args.device, repeats=3, precision=args.precision
            )
            write_json(args.measure, result)
            print(
                f"replay {result['replay_fps']:.2f} frames/s, model {result['model_fps']:.2f} frames/s "
                f"(ratio {result['ratio']:.2f}; in the loop {result['ratio_in_loop']:.2f}); "
                f"written to {args.measure}"
            )
            return 0
        settings = ReplaySettings(
            args.checkpoint,
            args.catalog,
            args.device,
            args.score_threshold,
            args.pose_source,
            tuple(args.known_objects),
            args.debug_image,
            args.precision,
        )
        res = replay(
            args.bag,
            settings,
            args.out,
            args.csv,
            args.through_node,
            args.topic,
            args.camera_info_topic,
            args.overwrite,
            not args.no_progress,
            PRIVATE_DOMAIN if args.private_domain else args.domain_id,
            log=lambda text: print(text, file=sys.stderr),
        )
    except (BagError, ReplayError, CheckpointError, ParamError, CatalogError, OutputExistsError) as exc:
        print(f"motpose replay: error: {exc}", file=sys.stderr)
        return 1
    print(
        f"{res.frames} frames replayed ({res.skipped} skipped), {res.detections} detections, "
        f"{res.fps:.2f} frames/s"
    )
    print(f"result bag: {res.out}\nresults CSV: {res.csv}")
    if res.metrics is not None:
        from motpose_core.eval.report import format_report

        print(format_report(res.metrics))
    return 0
