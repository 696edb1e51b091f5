"""Open any rosbag2 bag (MCAP or sqlite3), find its image and camera_info topics, validate it.

Every problem with the input (missing path, not a bag, truncated or corrupt storage, no image
topic, ambiguous topics) raises `BagError` whose message names the bag and the problem.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from rosbags.rosbag2 import Reader
from rosbags.rosbag2.errors import ReaderError

from motpose_ros.offline.bag.typestore import CAMERA_INFO, IMAGE, IMAGE_TYPES, typestore

GROUND_TRUTH_TOPIC = "/ground_truth/detections"
GROUND_TRUTH_2D_TOPIC = "/ground_truth/detections_2d"


class BagError(ValueError):
    """A bag cannot be used; the message names the bag and the problem."""


@dataclass(frozen=True)
class Topic:
    """One topic of a bag: name, message type and message count."""

    name: str
    msgtype: str
    count: int
    msgdef: str
    digest: str


@dataclass(frozen=True)
class BagMessage:
    """One stored message: topic, log time (ns) and CDR bytes."""

    topic: str
    msgtype: str
    timestamp: int
    data: bytes


class BagReader:
    """A rosbag2 bag opened for reading; use as a context manager.

    `path` may be a bag folder (with metadata.yaml) or a single .mcap / .db3 file.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag")
        if self.path.is_dir() and not (self.path / "metadata.yaml").is_file():
            raise BagError(f"{self.path}: not a rosbag2 bag (the folder has no metadata.yaml)")
        try:
            self._reader = Reader(self.path)
        except (ReaderError, OSError) as exc:
            raise BagError(f"{self.path}: not a rosbag2 bag ({exc})") from exc
        self.topics: dict[str, Topic] = {}
        self.custom_data: dict[str, str] = {}

    def __enter__(self) -> BagReader:
        try:
            self._reader.open()
        except Exception as exc:
            raise BagError(
                f"{self.path}: cannot open the bag, it may be truncated or corrupt ({exc})"
            ) from exc
        for name, info in self._reader.topics.items():
            if info.msgtype is None:
                raise BagError(f"{self.path}: topic {name} carries several message types")
            conn = info.connections[0]
            self.topics[name] = Topic(name, info.msgtype, info.msgcount, conn.msgdef.data, conn.digest)
        self.custom_data = dict(getattr(self._reader.storage.metadata, "custom", None) or {})
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._reader.is_open:
            self._reader.close()

    def topics_of_type(self, msgtypes: Sequence[str]) -> list[Topic]:
        return [t for t in self.topics.values() if t.msgtype in msgtypes]

    def messages(self, topics: Sequence[str] = ()) -> Iterator[BagMessage]:
        """Messages of `topics` (all when empty) in log-time order; storage errors become BagError."""
        conns = [c for c in self._reader.connections if not topics or c.topic in topics]
        try:
            for conn, timestamp, data in self._reader.messages(conns):
                yield BagMessage(conn.topic, conn.msgtype, timestamp, bytes(data))
        except BagError:
            raise
        except Exception as exc:
            raise BagError(
                f"{self.path}: cannot read the messages, the bag may be truncated or corrupt "
                f"({type(exc).__name__}: {exc})"
            ) from exc

    def deserialize(self, message: BagMessage) -> object:
        """The rosbags message object of `message` (standard ROS 2 Jazzy types and vision_msgs)."""
        try:
            return typestore().deserialize_cdr(message.data, message.msgtype)
        except Exception as exc:
            raise BagError(
                f"{self.path}: message on {message.topic} at {message.timestamp} ns cannot be "
                f"decoded as {message.msgtype} ({type(exc).__name__}: {exc})"
            ) from exc


def _listing(topics: Sequence[Topic]) -> str:
    return ", ".join(f"{t.name} ({t.msgtype})" for t in topics) or "none"


def select_image_topic(bag: BagReader, requested: str | None = None) -> Topic:
    """The image topic to process: `requested`, or the only Image / CompressedImage topic.

    A raw topic `X` and its `X/compressed` twin count as one stream; the raw one is chosen.
    """
    if requested is not None:
        topic = bag.topics.get(requested)
        if topic is None:
            raise BagError(f"{bag.path}: no topic {requested}; topics: {_listing(list(bag.topics.values()))}")
        if topic.msgtype not in IMAGE_TYPES:
            raise BagError(
                f"{bag.path}: topic {requested} is {topic.msgtype}, not an Image or CompressedImage"
            )
        return topic
    candidates = bag.topics_of_type(IMAGE_TYPES)
    if not candidates:
        raise BagError(
            f"{bag.path}: no image topic (sensor_msgs/msg/Image or CompressedImage); "
            f"topics: {_listing(list(bag.topics.values()))}"
        )
    raw = [t for t in candidates if t.msgtype == IMAGE]
    twins = (
        len(candidates) == 2
        and len(raw) == 1
        and any(t.name == f"{raw[0].name}/compressed" for t in candidates)
    )
    if twins:
        return raw[0]
    if len(candidates) > 1:
        raise BagError(f"{bag.path}: several image topics ({_listing(candidates)}); choose one with --topic")
    return candidates[0]


def image_base(topic: str) -> str:
    """The raw image topic a topic belongs to (`X/compressed` -> `X`)."""
    return topic.removesuffix("/compressed")


def select_camera_info_topic(bag: BagReader, image_topic: str, requested: str | None = None) -> Topic | None:
    """The camera_info topic for `image_topic`: `requested`, the only one, or the image's sibling.

    None when the bag has no CameraInfo topic (the caller warns and uses a default camera).
    """
    if requested is not None:
        topic = bag.topics.get(requested)
        if topic is None or topic.msgtype != CAMERA_INFO:
            raise BagError(
                f"{bag.path}: no CameraInfo topic {requested}; "
                f"CameraInfo topics: {_listing(bag.topics_of_type([CAMERA_INFO]))}"
            )
        return topic
    candidates = bag.topics_of_type([CAMERA_INFO])
    if len(candidates) <= 1:
        return candidates[0] if candidates else None
    base = image_base(image_topic)
    sibling = f"{base.rsplit('/', 1)[0]}/camera_info"
    for topic in candidates:
        if topic.name == sibling:
            return topic
    raise BagError(
        f"{bag.path}: several CameraInfo topics ({_listing(candidates)}) and none is {sibling}; "
        f"choose one with --camera-info-topic"
    )
