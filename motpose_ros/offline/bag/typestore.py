"""The rosbags typestore used for bag files: ROS 2 Jazzy types plus our vision_msgs build.

rosbags serialises and deserialises CDR without a ROS installation; it knows the standard Jazzy
messages but not vision_msgs, so the definitions in `interfaces/vision_msgs/msg/*.msg` (wire-identical
to vision_msgs 4.1.1) are registered on top.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

VISION_MSGS_DIR = Path(__file__).resolve().parents[3] / "interfaces" / "vision_msgs" / "msg"

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DETECTION_3D_ARRAY = "vision_msgs/msg/Detection3DArray"
DETECTION_2D_ARRAY = "vision_msgs/msg/Detection2DArray"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)


def _vision_msgs_dir() -> Path:
    """The folder of vision_msgs .msg files: the repository's, else the installed package's share."""
    if VISION_MSGS_DIR.is_dir():
        return VISION_MSGS_DIR
    import sys

    installed = Path(sys.prefix) / "share" / "vision_msgs" / "msg"
    if installed.is_dir():
        return installed
    raise FileNotFoundError(f"vision_msgs definitions not found in {VISION_MSGS_DIR} or {installed}")


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """ROS 2 Jazzy types with vision_msgs registered (built once per process)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for path in sorted(_vision_msgs_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"vision_msgs/msg/{path.stem}"))
    store.register(types)
    return store
