"""`motpose_node`: the MOTPose ROS 2 lifecycle node (multi-object 6-D poses from an RGB stream).

Lifecycle: configure loads the checkpoint (and builds the streaming predictor and tracker),
activate subscribes and starts the inference thread, deactivate stops it and frees the queued
frames, the temporal cache and the tracks, cleanup frees the model. With `autostart` (default) the
node configures and activates itself.

Inputs: `image` (sensor_msgs/Image) or, with `compressed`, `<image>/compressed`
(sensor_msgs/CompressedImage); `camera_info` for K (missing: the checkpoint's training camera,
with a warning once). The first image after activation waits up to CAMERA_INFO_WAIT_S for a
camera_info published beside it (the two topics arrive in either order). Outputs (headers copied
from the image): `~/poses`, `~/detections`, `~/detections_2d`, `~/markers`, `~/debug_image` (only
while subscribed), `~/label_info` (latched), `/diagnostics` once per second and, with `publish_tf`,
`/tf` (each detection as the transform `<class>_<id>` under the image's frame).

Threads: subscription callbacks only queue the message. The inference thread takes the newest
frame (live mode: frames arriving while busy replace the waiting one and are counted as dropped)
or every frame in order (`lossless`), decodes it and hands it to `motpose_ros.runtime.pipeline.FramePipeline`
(camera, temporal-buffer resets on time jumps / gaps / frame_id or resolution changes, model,
tracker, messages); this module is the ROS transport around it.
"""

from __future__ import annotations

import re
import sys
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header
from vision_msgs.msg import Detection2DArray, Detection3DArray, LabelInfo
from visualization_msgs.msg import MarkerArray

from motpose_core.catalog import CatalogError, ObjectCatalog, load_catalog
from motpose_ros.runtime import messages
from motpose_ros.runtime.image_conversion import ImageConversionError, compressed_to_rgb, image_to_rgb
from motpose_ros.runtime.params import (
    RUNTIME,
    NodeParams,
    ParamError,
    apply_updates,
    declare_parameters,
    image_qos,
    input_reliable,
    resolve_known_objects,
)
from motpose_ros.runtime.pipeline import (
    FRAME_OUTPUTS,
    GAP_PERIODS,
    FramePipeline,
    StreamMonitor,
    default_catalog,
    stamp_ns,
)

NODE_NAME = "motpose_node"
DIAGNOSTICS_PERIOD_S = 1.0
WORKER_JOIN_S = 30.0  # deactivate waits this long for the frame being processed
CAMERA_INFO_WAIT_S = 1.0  # the first image waits this long (from its arrival) for a camera_info
WARN_PERIOD_S = 5.0  # a warning of one kind is repeated at most this often
OUTPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
DEBUG_IMAGE_QOS = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)  # tf2_ros's TransformBroadcaster


@dataclass
class QueuedFrame:
    """A received image message, still encoded, with its arrival time (monotonic seconds) and the
    number of frames it replaced in the live slot (dropped by the node just before it)."""

    msg: Any
    compressed: bool
    received: float
    skipped: int = 0


class FrameQueue:
    """Hand-over between the subscription callback and the inference thread.

    Live mode keeps one slot: a frame arriving while one waits replaces it (`put` returns True:
    one frame dropped). Lossless mode is a FIFO of at most `limit` frames, processed in order; a
    frame arriving at a full queue is the one dropped (`put` returns True), so memory stays bounded
    when the input outpaces the model for long.
    """

    def __init__(self, lossless: bool, limit: int = 1) -> None:
        self.lossless = lossless
        self.limit = limit
        self._items: deque[QueuedFrame] = deque()
        self._cond = threading.Condition()

    def put(self, item: QueuedFrame) -> bool:
        with self._cond:
            if self.lossless and len(self._items) >= self.limit:
                return True
            dropped = not self.lossless and bool(self._items)
            if dropped:
                item.skipped += sum(1 + old.skipped for old in self._items)
                self._items.clear()
            self._items.append(item)
            self._cond.notify()
            return dropped

    def get(self, timeout: float) -> QueuedFrame | None:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def clear(self) -> None:
        with self._cond:
            self._items.clear()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class WarnThrottle:
    """Rate limit for warnings by kind: each kind is logged at once, then at most every `period_s`.
    (rclpy's throttle is per call site, so a second kind of bad input would never be logged.)"""

    def __init__(self, period_s: float = WARN_PERIOD_S) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    @staticmethod
    def kind_of(text: str) -> str:
        """A message with its numbers taken out: the same problem with other sizes is one kind."""
        return re.sub(r"\d+(\.\d+)?", "#", text)

    def ready(self, kind: str) -> bool:
        """True when a warning of `kind` may be logged now (and it counts as logged)."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(kind)
            if last is not None and now - last < self.period_s:
                return False
            self._last[kind] = now
            return True


class Stats:
    """Counters and per-period timings for /diagnostics (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.totals = {"received": 0, "processed": 0, "dropped": 0, "bad": 0, "errors": 0, "resets": 0,
                       "lost": 0}
        self._latency_ms: list[float] = []
        self._model_ms: list[float] = []
        self._period = {"received": 0, "processed": 0, "dropped": 0, "errors": 0, "bad": 0, "lost": 0}
        self._since = time.monotonic()

    def count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.totals[key] += n
            if key in self._period:
                self._period[key] += n

    def processed(self, latency_ms: float, model_ms: float) -> None:
        with self._lock:
            self.totals["processed"] += 1
            self._period["processed"] += 1
            self._latency_ms.append(latency_ms)
            self._model_ms.append(model_ms)

    def take_period(self) -> dict[str, Any]:
        """The values of the period since the last call, then a new period starts."""
        with self._lock:
            now = time.monotonic()
            dt = max(now - self._since, 1e-6)
            lat, mod = np.asarray(self._latency_ms), np.asarray(self._model_ms)
            out = {
                "rate_hz": self._period["processed"] / dt,
                "input_rate_hz": self._period["received"] / dt,
                "latency_ms_p50": float(np.median(lat)) if lat.size else 0.0,
                "latency_ms_max": float(lat.max()) if lat.size else 0.0,
                "model_ms_p50": float(np.median(mod)) if mod.size else 0.0,
                "dropped_in_period": self._period["dropped"],
                "errors_in_period": self._period["errors"],
                "bad_in_period": self._period["bad"],
                "lost_upstream_in_period": self._period["lost"],
                "frames_received": self.totals["received"],
                "frames_processed": self.totals["processed"],
                "dropped_frames": self.totals["dropped"],
                "frames_lost_upstream": self.totals["lost"],
                "bad_frames": self.totals["bad"],
                "inference_errors": self.totals["errors"],
                "buffer_resets": self.totals["resets"],
            }
            self._latency_ms, self._model_ms = [], []
            self._period = dict.fromkeys(self._period, 0)
            self._since = now
            return out


class MotposeNode(LifecycleNode):
    """The managed MOTPose node (see the module docstring)."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.params: NodeParams = declare_parameters(self)
        self.catalog: ObjectCatalog = self._load_catalog(self.params.catalog)
        resolve_known_objects(self.params.known_objects, self.catalog)  # ParamError at start
        self._active = False
        self._lock = threading.Lock()  # guards the pending runtime settings
        self._pending: dict[str, Any] = {}
        self._camera = None  # the camera of a cleaned-up pipeline, for the next one
        self._pipeline: FramePipeline | None = None
        self._last_header = None
        self._queue = FrameQueue(self.params.lossless, self.params.queue_limit)
        self._monitor = StreamMonitor()
        self._warn = WarnThrottle()
        self._image_reliable = False  # the reliability of the current image subscription
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._first_frame = True  # the next frame is the first since activation
        self._subs: list = []
        self._pubs: dict[str, Any] = {}
        self._diag_pub = None
        self._diag_timer = None
        self.stats = Stats()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._guard_change_state()

    # ---- parameters --------------------------------------------------------------------------
    @staticmethod
    def _load_catalog(path: str) -> ObjectCatalog:
        try:
            return load_catalog(path or default_catalog())
        except CatalogError as exc:
            raise ParamError(f"catalog: {exc}") from exc

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        changes = {p.name: p.value for p in parameters}
        try:
            configured = self._pipeline is not None
            if configured and changes.get("catalog", self.params.catalog) != self.params.catalog:
                raise ParamError("catalog: can only change while unconfigured (cleanup the node first)")
            new = apply_updates(self.params, changes, self._active)
            catalog = self._load_catalog(new.catalog) if new.catalog != self.params.catalog else self.catalog
            known_ids = resolve_known_objects(new.known_objects, catalog)
        except ParamError as exc:
            self.get_logger().warning(f"parameter update rejected: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        self.params, self.catalog = new, catalog
        with self._lock:
            if "known_objects" in changes:
                self._pending["known_objects"] = known_ids
            for name in RUNTIME - {"known_objects"}:  # known_objects: as ids, above
                if name in changes:
                    self._pending[name] = getattr(new, name)
        if "known_objects" in changes:
            self.get_logger().info(f"known_objects: {list(new.known_objects) or 'all objects'}")
        if "score_threshold" in changes and "label_info" in self._pubs:
            self._publish_label_info()
        return SetParametersResult(successful=True)

    # ---- lifecycle ---------------------------------------------------------------------------
    def _guard_change_state(self) -> None:
        """Answer a `change_state` request that names no transition of the current state with
        success=false (and a warning) instead of letting rclpy's service raise: rclpy 7.1 raises
        RCLError out of the executor for it, which ends the process."""
        service = getattr(self, "_service_change_state", None)
        if service is None:  # enable_communication_interface=False: no lifecycle services
            return
        upstream = service.callback

        def change_state(request, response):
            refusal = self.transition_refusal(request.transition.id, request.transition.label)
            if refusal is None:
                try:
                    return upstream(request, response)
                except _rclpy.RCLError as exc:
                    refusal = f"the state machine refused it: {exc}"
            self.get_logger().warning(f"lifecycle transition refused: {refusal}")
            response.success = False
            return response

        service.callback = change_state

    def transition_refusal(self, transition_id: int, label: str = "") -> str | None:
        """None when the transition (by `label` when given, else by id) starts from the current
        state; otherwise why it cannot be taken."""
        machine = self._state_machine
        state = machine.current_state[1]
        available = {(t[0], t[1]) for t in machine.available_transitions}
        if any((label and t_label == label) or (not label and t_id == transition_id)
               for t_id, t_label in available):
            return None
        names = {t[0]: t[1] for t in machine.transition_graph}
        asked = label or names.get(transition_id, f"id {transition_id}")
        return (f"'{asked}' is not a transition from state '{state}' "
                f"(available: {', '.join(sorted(t_label for _, t_label in available))})")

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._build_pipeline()
        except (ValueError, OSError, RuntimeError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            self._pipeline = None
            return TransitionCallbackReturn.FAILURE
        self._pubs = {
            "poses": self.create_lifecycle_publisher(PoseArray, "~/poses", OUTPUT_QOS),
            "detections": self.create_lifecycle_publisher(Detection3DArray, "~/detections", OUTPUT_QOS),
            "detections_2d": self.create_lifecycle_publisher(Detection2DArray, "~/detections_2d", OUTPUT_QOS),
            "markers": self.create_lifecycle_publisher(MarkerArray, "~/markers", OUTPUT_QOS),
            "debug_image": self.create_lifecycle_publisher(Image, "~/debug_image", DEBUG_IMAGE_QOS),
            "label_info": self.create_lifecycle_publisher(LabelInfo, "~/label_info", LATCHED_QOS),
        }
        if self.params.publish_tf:
            from tf2_msgs.msg import TFMessage

            self._pubs["tf"] = self.create_lifecycle_publisher(TFMessage, "/tf", TF_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", OUTPUT_QOS)
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self.get_logger().info("configured")
        return super().on_configure(state)

    def _build_pipeline(self) -> None:
        p = self.params
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                pipeline = FramePipeline(p, self.catalog, self._camera, self._on_reset, self._on_fallback,
                                         self._on_rescale)
            finally:
                for w in caught:
                    self.get_logger().warning(str(w.message))
        self._pipeline = pipeline
        cfg, window = pipeline.model_cfg, pipeline.window
        self.get_logger().info(
            f"loaded {pipeline.checkpoint} on {pipeline.device} ({pipeline.precision}): "
            f"{cfg.backbone}, {cfg.num_queries} queries, "
            f"input {cfg.image_size[0]}x{cfg.image_size[1]}, window {window} (trained {cfg.window}), "
            f"temporal fusion {'on' if window > 1 else 'off'}, poses {p.pose_source}, "
            f"catalogue {self.catalog.source}")

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        p = self.params
        self._last_header = None
        self._pipeline.reset()
        self._first_frame = True
        self._queue = FrameQueue(p.lossless, p.queue_limit)
        self._monitor = StreamMonitor()
        self._subscribe_inputs(self._publishers_reliable())
        self._stop.clear()
        self._worker = threading.Thread(target=self._run_worker, name="motpose-inference", daemon=True)
        self._worker.start()
        ret = super().on_activate(state)
        self._active = True
        self._publish_label_info()
        self.get_logger().info(f"activated: {'lossless' if p.lossless else 'live'} mode, input "
                               f"{self._subs[0].topic_name} ({self._qos_text()})")
        return ret

    def _image_topic(self) -> str:
        topic = self.resolve_topic_name("image")
        return topic + "/compressed" if self.params.compressed else topic

    def _publishers_reliable(self) -> bool | None:
        """True when every publisher of the image topic offers reliable, False when one does not,
        None when there is none (yet)."""
        infos = self.get_publishers_info_by_topic(self._image_topic())
        if not infos:
            return None
        return all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)

    def _subscribe_inputs(self, publishers_reliable: bool | None) -> None:
        """(Re)create the image and camera_info subscriptions with the QoS the parameters and the
        publishers give (params.image_qos). Live auto subscribes camera_info best effort, which hears
        every publisher (a driver may offer the two topics differently; each camera_info repeats K)."""
        for sub in self._subs:
            self.destroy_subscription(sub)
        qos = image_qos(self.params, publishers_reliable)
        self._image_reliable = input_reliable(self.params, publishers_reliable)
        if self.params.compressed:
            image = self.create_subscription(CompressedImage, self._image_topic(), self._on_compressed, qos)
        else:
            image = self.create_subscription(Image, "image", self._on_image, qos)
        info_qos = image_qos(self.params, None) if not self.params.lossless else qos
        self._subs = [image, self.create_subscription(CameraInfo, "camera_info", self._on_camera_info,
                                                      info_qos)]

    def _qos_text(self) -> str:
        sub = self._subs[0] if self._subs else None
        depth = sub.qos_profile.depth if sub is not None else 0
        text = f"{'reliable' if self._image_reliable else 'best effort'}, keep last {depth}"
        return text + (", auto" if self.params.qos_reliability == "auto" else "")

    def _follow_publishers(self) -> None:
        """Live mode with qos_reliability auto: re-subscribe when the publishers' reliability changed
        (a reliable camera driver appeared, or a best-effort one that a reliable subscription would
        not hear)."""
        if not self._active:
            return
        if self._image_reliable:
            self._warn_best_effort_publishers()
        if self.params.lossless or self.params.qos_reliability != "auto":
            return
        publishers_reliable = self._publishers_reliable()
        if publishers_reliable is None or publishers_reliable == self._image_reliable:
            return
        self._subscribe_inputs(publishers_reliable)
        self.get_logger().info(
            f"input QoS follows the publishers of {self._image_topic()}: {self._qos_text()}")

    def _warn_best_effort_publishers(self) -> None:
        """A reliable subscription does not hear a best-effort publisher: say so instead of silence."""
        topic = self._image_topic()
        lossy = [i.node_name for i in self.get_publishers_info_by_topic(topic)
                 if i.qos_profile.reliability != ReliabilityPolicy.RELIABLE]
        if lossy:
            names = ", ".join(sorted(set(lossy)))
            self._warning("incompatible publisher",
                          f"{topic}: publisher(s) {names} offer best effort, which the reliable "
                          f"subscription ({self._qos_text()}) does not receive; publish reliable (e.g. "
                          "ros2 bag play --qos-profile-overrides-path) or set qos_reliability: "
                          "best_effort without lossless")

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if not self._stop_processing():
            return TransitionCallbackReturn.ERROR
        if "markers" in self._pubs:
            self._pubs["markers"].publish(messages.delete_all_markers(self._last_header or Header()))
        self.get_logger().info("deactivated")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info("cleaned up")
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if not self._stop_processing():
            return TransitionCallbackReturn.ERROR
        self._release()
        return super().on_shutdown(state)

    def _stop_processing(self) -> bool:
        """Unsubscribe, stop the inference thread, free queued frames, temporal cache and tracks.
        False (logged) when the inference thread does not finish its frame within WORKER_JOIN_S."""
        self._active = False
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=WORKER_JOIN_S)
            if self._worker.is_alive():
                self.get_logger().error(f"the inference thread did not stop within {WORKER_JOIN_S:.0f} s")
                return False
            self._worker = None
        self._queue.clear()
        if self._pipeline is not None:
            self._pipeline.reset()
        self._free_device_memory()
        return True

    def _release(self) -> None:
        """Free the model and the publishers (back to unconfigured)."""
        for pub in self._pubs.values():
            self.destroy_lifecycle_publisher(pub)
        self._pubs = {}
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        if self._diag_pub is not None:
            self.destroy_publisher(self._diag_pub)
            self._diag_pub = None
        if self._pipeline is not None:
            self._camera = self._pipeline.camera
        self._pipeline = None
        self._free_device_memory()

    @staticmethod
    def _free_device_memory() -> None:
        torch = sys.modules.get("torch")
        if torch is not None and torch.cuda.is_available():
            torch.cuda.empty_cache()

    # ---- subscription callbacks (never block) --------------------------------------------------
    def _on_image(self, msg: Image) -> None:
        self._enqueue(QueuedFrame(msg, False, time.monotonic()))

    def _on_compressed(self, msg: CompressedImage) -> None:
        self._enqueue(QueuedFrame(msg, True, time.monotonic()))

    def _enqueue(self, frame: QueuedFrame) -> None:
        self.stats.count("received")
        header = frame.msg.header
        lost = self._monitor.observe(stamp_ns(header), header.frame_id)
        if lost:
            self.stats.count("lost", lost)
            period = self._monitor.period_s or 0.0
            self._warning("lost", f"about {lost} frame(s) lost before the node (a gap of "
                                  f"{lost + 1} frame periods of {period * 1e3:.0f} ms in the stamps of "
                                  f"{header.frame_id!r}); see the README's transport notes")
        if self._queue.put(frame):
            self.stats.count("dropped")
            if self._queue.lossless:
                self._warning("queue full",
                              f"lossless queue full ({self._queue.limit} frames): frame dropped; publish "
                              "slower (e.g. ros2 bag play --rate 0.5) or raise queue_limit")

    def _warning(self, kind: str, text: str) -> None:
        """Log `text` unless a warning of `kind` was logged in the last WARN_PERIOD_S."""
        if self._warn.ready(kind):
            self.get_logger().warning(text)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            first = self._pipeline.set_camera_info(msg)
        except ImageConversionError as exc:
            text = f"camera_info skipped: {exc}"
            self._warning(WarnThrottle.kind_of(text), text)
            return
        if first:
            K = self._pipeline.camera[0]
            self.get_logger().info(f"camera_info received: fx={K[0, 0]:.1f} fy={K[1, 1]:.1f} "
                                   f"cx={K[0, 2]:.1f} cy={K[1, 2]:.1f} for {msg.width}x{msg.height}")

    # ---- inference thread ----------------------------------------------------------------------
    def _run_worker(self) -> None:
        while not self._stop.is_set():
            frame = self._queue.get(timeout=0.1)
            if frame is None:
                continue
            try:
                self._process(frame)
            except Exception as exc:
                self.stats.count("errors")
                self.get_logger().error(f"inference failed on a frame: {type(exc).__name__}: {exc}",
                                        throttle_duration_sec=5.0)

    def _decode(self, frame: QueuedFrame) -> np.ndarray | None:
        try:
            return compressed_to_rgb(frame.msg) if frame.compressed else image_to_rgb(frame.msg)
        except ImageConversionError as exc:
            self.stats.count("bad")
            text = f"image skipped: {exc}"
            self._warning(WarnThrottle.kind_of(text), text)
            return None

    def _on_fallback(self, K: np.ndarray, size: tuple[int, int]) -> None:
        self.get_logger().warning(
            f"no camera_info on {self.resolve_topic_name('camera_info')}: using the checkpoint's "
            f"training camera (fx={K[0, 0]:.1f}, fy={K[1, 1]:.1f} at {size[0]}x{size[1]}) "
            "until one arrives")

    def _on_rescale(self, info_wh: tuple[int, int], image_wh: tuple[int, int]) -> None:
        self.get_logger().warning(
            f"camera_info on {self.resolve_topic_name('camera_info')} is for {info_wh[0]}x{info_wh[1]} "
            f"images but the images are {image_wh[0]}x{image_wh[1]}: K is scaled to the image (check "
            "that the two topics belong to the same camera stream)")

    def _on_reset(self, reason: str) -> None:
        self.stats.count("resets")
        self.get_logger().info(f"temporal buffer reset: {reason}")

    def _apply_pending(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        self._pipeline.update(pending)

    def _process(self, frame: QueuedFrame) -> None:
        rgb = self._decode(frame)
        if rgb is None:
            return
        if self._first_frame:
            self._first_frame = False
            self._wait_for_camera_info(frame.received + CAMERA_INFO_WAIT_S)
        self._apply_pending()
        pubs = self._pubs
        wanted = [name for name in FRAME_OUTPUTS if name in pubs and pubs[name].get_subscription_count() > 0]
        period = self._monitor.period_s
        allowed_gap_s = (frame.skipped + GAP_PERIODS) * period if period is not None else 0.0
        result = self._pipeline.process(frame.msg.header, rgb, wanted,
                                        emit=lambda name, msg: pubs[name].publish(msg),
                                        allowed_gap_s=allowed_gap_s)
        self._last_header = frame.msg.header
        self.stats.processed((time.monotonic() - frame.received) * 1e3, result.model_ms)

    def _wait_for_camera_info(self, deadline: float) -> None:
        """Until a camera_info has arrived, the monotonic `deadline` or deactivation."""
        while self._pipeline.camera is None and time.monotonic() < deadline and not self._stop.is_set():
            self._stop.wait(0.01)

    def _publish_label_info(self) -> None:
        header = Header(frame_id="")
        header.stamp = self.get_clock().now().to_msg()
        info = messages.label_info(self.catalog, header, self.params.score_threshold)
        self._pubs["label_info"].publish(info)

    def _publish_diagnostics(self) -> None:
        if self._diag_pub is None:
            return
        self._follow_publishers()
        values = self.stats.take_period()
        values["state"] = "active" if self._active else "inactive"
        values["queue_length"] = len(self._queue)
        values["mode"] = "lossless" if self.params.lossless else "live"
        values["input_qos"] = self._qos_text()
        period = self._monitor.period_s
        values["frame_period_ms"] = round(period * 1e3, 1) if period is not None else 0.0
        pipeline = self._pipeline
        camera = pipeline.camera if pipeline is not None else self._camera
        values["frames_in_window"] = pipeline.frames_in_window if pipeline is not None else 0
        values["camera_info"] = "received" if camera is not None else "fallback (training camera)"
        level, message = DiagnosticStatus.OK, "ok"
        if not self._active:
            message = "inactive"
        elif values["errors_in_period"]:
            level, message = DiagnosticStatus.ERROR, "inference errors"
        elif values["lost_upstream_in_period"]:
            level, message = DiagnosticStatus.WARN, "frames lost before the node (gaps in the stamps)"
        elif values["bad_in_period"]:
            level, message = DiagnosticStatus.WARN, "rejected frames (bad images, see the log)"
        elif values["dropped_in_period"]:
            level, message = DiagnosticStatus.WARN, "dropping frames (inference slower than the input)"
        elif values["frames_received"] and camera is None:
            level, message = DiagnosticStatus.WARN, "no camera_info: using the training camera"
        stamp = self.get_clock().now().to_msg()
        name = f"{self.get_name()}: inference"
        self._diag_pub.publish(messages.diagnostics(stamp, name, level, message, values))


def main(args: list[str] | None = None) -> int:
    """Entry point of `motpose_node` (`ros2 run motpose motpose_node --ros-args ...`)."""
    rclpy.init(args=args)
    try:
        node = MotposeNode()
    except (ParamError, ParameterException) as exc:
        rclpy.logging.get_logger(NODE_NAME).error(f"invalid parameters: {exc}")
        rclpy.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    code = 0
    try:
        if node.params.autostart:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                node.get_logger().error("autostart: configure failed (see above); exiting")
                code = 1
            elif node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                node.get_logger().error("autostart: activate failed; exiting")
                code = 1
        else:
            name = node.get_fully_qualified_name()
            node.get_logger().info(f"unconfigured (autostart false): waiting for a lifecycle manager or "
                                   f"`ros2 lifecycle set {name} configure`")
        if code == 0:
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node._stop_processing()
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
