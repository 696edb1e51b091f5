"""Bag input of `motpose replay` and the tools that read a bag's images: select the image and
camera_info topics and read the small side data (`scan_bag`: camera_info, ground truth keyed by
header stamp), then iterate the decoded images in log order, each with its camera_info
(`iter_frames`), optionally read ahead by a background thread (`prefetched`); `model_inputs` is
what a model sees of every image (RGB and K at the image's size).
"""

from __future__ import annotations

import importlib
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from motpose_ros.offline.bag.reader import (
    GROUND_TRUTH_2D_TOPIC,
    GROUND_TRUTH_TOPIC,
    BagError,
    BagMessage,
    BagReader,
    Topic,
    select_camera_info_topic,
    select_image_topic,
)
from motpose_ros.offline.bag.typestore import COMPRESSED_IMAGE, DETECTION_2D_ARRAY, DETECTION_3D_ARRAY

if TYPE_CHECKING:
    from motpose_ros.runtime.pipeline import Camera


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


def header_ns(msg) -> int:
    """The header stamp of a message in nanoseconds."""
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
            (gt3d if m.topic == GROUND_TRUTH_TOPIC else gt2d)[header_ns(msg)] = msg
    return BagInput(bag.path, image, info, infos, gt3d, gt2d, dict(bag.custom_data))


def rclpy_type(msgtype: str) -> type:
    """The rclpy message class of a type name such as `sensor_msgs/msg/Image`."""
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


class CameraInfoIndex:
    """The camera_info to use for an image: same header stamp, else the latest one before, else the first."""

    def __init__(self, infos: list[BagMessage]) -> None:
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import CameraInfo

        decoded = [(m, deserialize_message(m.data, CameraInfo)) for m in infos]
        decoded.sort(key=lambda x: header_ns(x[1]))
        self._stamps = [header_ns(msg) for _, msg in decoded]
        self._items = decoded

    def lookup(self, stamp: int) -> tuple[BagMessage, Any] | None:
        if not self._items:
            return None
        k = int(np.searchsorted(self._stamps, stamp, side="right")) - 1
        return self._items[max(k, 0)]


@dataclass
class InputFrame:
    """One decoded image of a bag with the camera_info that goes with it."""

    index: int
    timestamp: int  # log time (ns)
    message: BagMessage
    msg: Any  # rclpy Image / CompressedImage
    rgb: np.ndarray
    camera_info: tuple[BagMessage, Any] | None

    @property
    def camera(self) -> Camera | None:
        """(K, (W, H)) of its camera_info; None without one or when it is invalid (the node skips it)."""
        from motpose_ros.runtime.image_conversion import ImageConversionError
        from motpose_ros.runtime.pipeline import camera_from_info

        if self.camera_info is None:
            return None
        try:
            return camera_from_info(self.camera_info[1])
        except ImageConversionError:
            return None


def iter_frames(bag: BagReader, inp: BagInput, skipped: list[str]) -> Iterator[InputFrame]:
    """Decoded images in log order; undecodable ones are skipped (as the node does) and noted.

    The first image must decode: a bag whose encoding we cannot read raises BagError at once.
    """
    from rclpy.serialization import deserialize_message

    from motpose_ros.runtime.image_conversion import ImageConversionError, compressed_to_rgb, image_to_rgb

    cls = rclpy_type(inp.image.msgtype)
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
        yield InputFrame(index, m.timestamp, m, msg, rgb, infos.lookup(header_ns(msg)))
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


def model_inputs(bag: str | Path, fallback: Camera) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb, K at the image's size) of every decodable image of `bag`, in log order; K from the
    frame's camera_info, else `fallback` (K, (W, H)), the checkpoint's training camera."""
    from motpose_ros.runtime.pipeline import K_for_size

    with BagReader(bag) as reader:
        frames = list(iter_frames(reader, scan_bag(reader, None, None), []))
    out = []
    for f in frames:
        K, size = f.camera or fallback
        out.append((f.rgb, K_for_size(K, size, (f.rgb.shape[1], f.rgb.shape[0]))))
    return out
