"""Per-frame processing of `motpose_node` without ROS transport: a decoded image in, the messages of
the node's per-frame outputs out.

`FramePipeline` loads the checkpoint into a `StreamingPredictor` (window and temporal fusion from
the node parameters) and, for each image: takes K from the latest camera_info (else the
checkpoint's training camera), rescaled to the image's size (with one warning per pair of sizes);
resets the temporal buffer and the tracker when time jumps backwards, the gap exceeds both
`max_gap_s` and the gap the caller explains (`allowed_gap_s`: the node allows a frame lost on the
way and the frames it dropped itself), or the frame_id or resolution changes; runs the model and
the tracker; builds the asked-for messages (`motpose_ros.runtime.messages`),
with the marker bookkeeping: DELETE for track ids that vanished, DELETEALL first after a reset.
`motpose_node` publishes the messages; `motpose replay` (direct mode) records them.
`StreamMonitor` watches the stamps of every received image: the frame period (median spacing) and an
estimate of the frames lost before the node (gaps of several periods).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from motpose_core.catalog import ObjectCatalog
from motpose_core.geometry import centred_pinhole, scale_intrinsics
from motpose_ros.runtime import messages
from motpose_ros.runtime.image_conversion import camera_info_to_K, rgb_to_image
from motpose_ros.runtime.overlay import draw_detections
from motpose_ros.runtime.params import RUNTIME, NodeParams, resolve_known_objects

FRAME_OUTPUTS = ("poses", "detections", "detections_2d", "tf", "markers", "debug_image")
GAP_PERIODS = 2.5  # a gap of up to this many frame periods (one frame lost) never resets the buffer
Camera = tuple[np.ndarray, tuple[int, int]]  # K (3, 3) for an image of (W, H) pixels, 0 = unknown


def fallback_camera(cfg, extra: dict) -> Camera:
    """The training camera of a checkpoint: (K, (W, H)) from extra["camera_K"] / ["image_size"],
    else a pinhole with the config's f_train centred in the model input size."""
    K_raw, size = extra.get("camera_K"), extra.get("image_size")
    if isinstance(K_raw, list) and isinstance(size, list) and len(size) == 2 \
            and all(isinstance(v, int) and v > 0 for v in size):
        try:
            K = np.asarray(K_raw, dtype=np.float64)
        except (TypeError, ValueError):
            K = np.zeros(0)
        if K.shape == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0:
            return K, (size[0], size[1])
    w, h = cfg.image_size
    return centred_pinhole(cfg.f_train, (w, h)), (int(w), int(h))


def K_for_size(K: np.ndarray, size: tuple[int, int], image_wh: tuple[int, int]) -> np.ndarray:
    """K (for an image of `size` (W, H), 0 = unknown) rescaled to an image of `image_wh`."""
    w, h = size
    if w <= 0 or h <= 0 or (w, h) == tuple(image_wh):
        return K
    return scale_intrinsics(K, image_wh[0] / w, image_wh[1] / h)


def camera_from_info(msg) -> Camera:
    """(K, (W, H)) of a sensor_msgs/CameraInfo; ImageConversionError for an invalid one."""
    return camera_info_to_K(msg), (int(msg.width), int(msg.height))


@dataclass
class FrameResult:
    """What one frame gave: the messages (output short name -> rclpy message, FRAME_OUTPUTS order,
    only the asked-for outputs), the detections with their track ids, the K used and the model time."""

    messages: dict[str, Any]
    detections: list
    track_ids: list[int]
    K: np.ndarray  # (3, 3) for the image's pixels
    model_ms: float


def _beside_or_shared(source: Path, share_subdir: str) -> Path | None:
    """`source` (a file beside the sources: checkout, pip -e) when it exists, else the file of that
    name in the package's share folder under `share_subdir` (colcon install); None when neither."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    if source.is_file():
        return source
    try:
        installed = Path(get_package_share_directory("motpose")) / share_subdir / source.name
    except (PackageNotFoundError, OSError):  # not installed, or no ament prefix (AMENT_PREFIX_PATH unset)
        return None
    return installed if installed.is_file() else None


def find_shipped_checkpoint() -> Path | None:
    """The shipped model beside the sources (checkout, pip -e), else in the package's share folder
    (colcon install); None when neither exists."""
    from motpose_core.checkpoint import SHIPPED_CHECKPOINT

    return _beside_or_shared(SHIPPED_CHECKPOINT, "models")


def default_catalog() -> Path:
    """The default object catalogue (config/objects/ycbv.yaml) beside the sources, else in the share
    folder (colcon install); the source path when neither exists (load_catalog then names it)."""
    from motpose_core.catalog import DEFAULT_CATALOG

    return _beside_or_shared(DEFAULT_CATALOG, "config/objects") or DEFAULT_CATALOG


def shipped_checkpoint() -> Path:
    """`find_shipped_checkpoint()`, or a ValueError naming the missing file."""
    from motpose_core.checkpoint import SHIPPED_CHECKPOINT

    found = find_shipped_checkpoint()
    if found is None:
        raise ValueError(f"parameter 'checkpoint' is empty and the shipped model {SHIPPED_CHECKPOINT} is "
                         "missing: give the path of a MOTPose checkpoint")
    return found


class StreamMonitor:
    """The spacing of the stamps of an image stream (every received frame, in arrival order).

    `period_s` is the 10th percentile of the last `history` spacings (None before `min_spacings`):
    the spacing of consecutive frames even when most frames are lost (a median would take the gaps
    for the period). A gap of more than 1.5 periods counts round(gap / period) - 1 frames lost
    before the node (a camera that skips frames looks the same: it is an estimate); a gap of more
    than `pause_periods` is a pause of the stream, not a loss. Time going backwards or a new
    frame_id starts over without counting. Thread-safe (observed in one thread,
    read in another).
    """

    def __init__(self, history: int = 100, min_spacings: int = 3, pause_periods: float = 30.0) -> None:
        self._lock = threading.Lock()
        self._pause = pause_periods
        self._spacings: deque[int] = deque(maxlen=history)
        self._min = min_spacings
        self._last: tuple[int, str] | None = None
        self.lost = 0

    @property
    def period_s(self) -> float | None:
        with self._lock:
            return self._period()

    def _period(self) -> float | None:
        if len(self._spacings) < self._min:
            return None
        return float(np.percentile(np.asarray(self._spacings), 10)) / 1e9

    def observe(self, stamp_ns: int, frame_id: str) -> int:
        """Record one received frame; returns the frames estimated lost just before it."""
        with self._lock:
            return self._observe(stamp_ns, frame_id)

    def _observe(self, stamp_ns: int, frame_id: str) -> int:
        last, self._last = self._last, (stamp_ns, frame_id)
        if last is None or frame_id != last[1] or stamp_ns < last[0]:
            if last is not None:
                self._spacings.clear()
            return 0
        gap = stamp_ns - last[0]
        period = self._period()
        if period is not None and gap > self._pause * period * 1e9:
            return 0
        lost = 0
        if period is not None and gap > 1.5 * period * 1e9:
            lost = round(gap / (period * 1e9)) - 1
            self.lost += lost
        if gap > 0:
            self._spacings.append(gap)
        return lost


def stamp_ns(header) -> int:
    """Nanoseconds of a header's stamp."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


class FramePipeline:
    """The node's per-frame logic (module docstring). `camera` is the camera to start with;
    `on_reset(reason)` is called when the temporal buffer is reset, `on_fallback(K, size)` the first
    time (since construction or `reset`) a frame has no camera_info and gets the training camera,
    `on_rescale(info_wh, image_wh)` the first time a camera_info of one size is used for images of
    another (K is scaled to the image).

    `set_camera_info` may be called from another thread than `process`; `update` changes the
    parameters that may change between frames.
    """

    UPDATABLE = RUNTIME  # the node's parameters that change while it is active

    def __init__(self, params: NodeParams, catalog: ObjectCatalog, camera: Camera | None = None,
                 on_reset: Callable[[str], None] | None = None,
                 on_fallback: Callable[[np.ndarray, tuple[int, int]], None] | None = None,
                 on_rescale: Callable[[tuple[int, int], tuple[int, int]], None] | None = None) -> None:
        from motpose_core.checkpoint import load_checkpoint
        from motpose_core.device import resolve_device
        from motpose_core.model.streaming import StreamingPredictor
        from motpose_core.precision import checkpoint_precision
        from motpose_core.tracking import Tracker

        self.checkpoint = Path(params.checkpoint) if params.checkpoint else shipped_checkpoint()
        self.catalog = catalog
        self.max_gap_s = params.max_gap_s
        self.device = resolve_device(params.device)
        model, self.model_cfg, extra = load_checkpoint(self.checkpoint, self.device)
        window = (params.window or None) if params.temporal_fusion else 1
        known = resolve_known_objects(params.known_objects, catalog)
        precision = checkpoint_precision(params.precision, extra.get("precision"), self.device)
        self.predictor = StreamingPredictor(model, catalog, self.device, params.score_threshold,
                                            params.pose_source, known, window=window, precision=precision,
                                            duplicate_iou=params.duplicate_iou)
        self.tracker = Tracker()
        self.fallback = fallback_camera(self.model_cfg, extra)
        self._on_reset, self._on_fallback, self._on_rescale = on_reset, on_fallback, on_rescale
        self._rescaled: set[tuple[tuple[int, int], tuple[int, int]]] = set()
        self._lock = threading.Lock()  # guards the camera
        self._camera = camera
        self.reset()

    @property
    def window(self) -> int:
        """Frames the temporal buffer holds (1: temporal fusion off)."""
        return self.predictor.window

    @property
    def frames_in_window(self) -> int:
        """Frames in the temporal buffer now."""
        return self.predictor.frames_in_window

    @property
    def precision(self) -> str:
        """The compute precision the model runs in on this device."""
        return self.predictor.precision

    def update(self, changes: Mapping[str, Any]) -> None:
        """Apply parameter changes between frames: `known_objects` (object ids, None = all objects),
        `score_threshold`, `duplicate_iou`, `max_gap_s`; ValueError for another name."""
        unknown = set(changes) - self.UPDATABLE
        if unknown:
            updatable = ", ".join(sorted(self.UPDATABLE))
            raise ValueError(f"cannot update {sorted(unknown)}; updatable: {updatable}")
        if "known_objects" in changes:
            self.predictor.set_known_objects(changes["known_objects"])
        if "score_threshold" in changes:
            self.predictor.score_threshold = changes["score_threshold"]
        if "duplicate_iou" in changes:
            self.predictor.duplicate_iou = changes["duplicate_iou"]
        if "max_gap_s" in changes:
            self.max_gap_s = changes["max_gap_s"]

    @property
    def camera(self) -> Camera | None:
        """The latest camera_info's (K, (W, H)), None before the first one."""
        with self._lock:
            return self._camera

    def set_camera_info(self, msg) -> bool:
        """Use this sensor_msgs/CameraInfo from now on; True when it is the first one.
        ImageConversionError (nothing changed) for an invalid one."""
        camera = camera_from_info(msg)
        with self._lock:
            first = self._camera is None
            self._camera = camera
        return first

    def reset(self) -> None:
        """Start over: empty temporal buffer, no tracks, no previous frame or markers."""
        self.predictor.reset()
        self.tracker.reset()
        self._last: tuple[int, str, tuple[int, int]] | None = None
        self._marker_ids: set[int] = set()
        self._clear_markers = False
        self._warned_fallback = False

    def process(self, header, rgb: np.ndarray, outputs: Collection[str] = FRAME_OUTPUTS,
                emit: Callable[[str, Any], None] | None = None, allowed_gap_s: float = 0.0) -> FrameResult:
        """One decoded (H, W, 3) RGB image with its header -> the messages of `outputs` and more.
        `emit(name, msg)` is called with each message as soon as it is built, in FRAME_OUTPUTS order
        (the node publishes the poses before it draws the markers and the debug image). A gap to the
        previous frame resets the temporal buffer only when longer than `max_gap_s` and
        `allowed_gap_s`."""
        unknown = set(outputs) - set(FRAME_OUTPUTS)
        if unknown:
            raise ValueError(f"unknown outputs {sorted(unknown)}; known: {', '.join(FRAME_OUTPUTS)}")
        image_wh = (int(rgb.shape[1]), int(rgb.shape[0]))
        K = self._camera_K(image_wh)
        reason = self._reset_reason(header, image_wh, allowed_gap_s)
        if reason is not None:
            self.predictor.reset()
            self.tracker.reset()
            self._clear_markers = True
            if self._on_reset is not None:
                self._on_reset(reason)
        t0 = time.perf_counter()
        detections = self.predictor.step(rgb, K)
        model_ms = (time.perf_counter() - t0) * 1e3
        track_ids = self.tracker.update([d.obj_id for d in detections],
                                        np.array([d.t for d in detections]).reshape(-1, 3),
                                        np.array([d.box_xyxy for d in detections]).reshape(-1, 4))
        msgs = self._messages(header, rgb, K, detections, track_ids, set(outputs), emit)
        return FrameResult(msgs, detections, track_ids, K, model_ms)

    def _camera_K(self, image_wh: tuple[int, int]) -> np.ndarray:
        camera = self.camera
        if camera is not None:
            info_wh = camera[1]
            if min(info_wh) > 0 and info_wh != image_wh and (info_wh, image_wh) not in self._rescaled:
                self._rescaled.add((info_wh, image_wh))
                if self._on_rescale is not None:
                    self._on_rescale(info_wh, image_wh)
            return K_for_size(camera[0], info_wh, image_wh)
        K, size = self.fallback
        if not self._warned_fallback:
            self._warned_fallback = True
            if self._on_fallback is not None:
                self._on_fallback(K, size)
        return K_for_size(K, size, image_wh)

    def _reset_reason(self, header, image_wh: tuple[int, int], allowed_gap_s: float) -> str | None:
        stamp = stamp_ns(header)
        last, self._last = self._last, (stamp, header.frame_id, image_wh)
        if last is None:
            return None
        last_stamp, last_frame, last_wh = last
        if header.frame_id != last_frame:
            return f"frame_id changed from {last_frame!r} to {header.frame_id!r}"
        if image_wh != last_wh:
            return f"resolution changed from {last_wh[0]}x{last_wh[1]} to {image_wh[0]}x{image_wh[1]}"
        if stamp < last_stamp:
            return f"time jumped backwards by {(last_stamp - stamp) / 1e9:.3f} s"
        gap = (stamp - last_stamp) / 1e9
        if gap > max(self.max_gap_s, allowed_gap_s):
            allowed = f" and the {allowed_gap_s:.3f} s the frame rate explains" if allowed_gap_s else ""
            return f"gap of {gap:.3f} s exceeds max_gap_s {self.max_gap_s}{allowed}"
        return None

    def _messages(self, header, rgb: np.ndarray, K: np.ndarray, detections: list, track_ids: list[int],
                  wanted: set[str], emit: Callable[[str, Any], None] | None) -> dict[str, Any]:
        """The wanted messages, each passed to `emit` once built; the marker ids are tracked whether
        or not markers are wanted."""
        catalog = self.catalog
        poses = messages.poses(detections) if wanted else []
        out: dict[str, Any] = {}

        def put(name: str, msg: Any) -> None:
            out[name] = msg
            if emit is not None:
                emit(name, msg)

        if "poses" in wanted:
            put("poses", messages.pose_array(detections, header, poses))
        if "detections" in wanted:
            put("detections", messages.detection3d_array(detections, track_ids, header, catalog, poses))
        if "detections_2d" in wanted:
            put("detections_2d", messages.detection2d_array(detections, track_ids, header, catalog, poses))
        if "tf" in wanted:
            put("tf", messages.tf_message(detections, track_ids, header, catalog, poses))
        current = set(track_ids)
        if "markers" in wanted:
            vanished = [] if self._clear_markers else sorted(self._marker_ids - current)
            markers = messages.marker_array(detections, track_ids, header, catalog, vanished, poses)
            if self._clear_markers:
                markers.markers.insert(0, messages.delete_all_markers(header).markers[0])
                self._clear_markers = False
            put("markers", markers)
        self._marker_ids = current
        if "debug_image" in wanted:
            overlay = draw_detections(rgb, detections, K, catalog, track_ids)
            put("debug_image", rgb_to_image(overlay, messages.copy_header(header), "rgb8"))
        return out
