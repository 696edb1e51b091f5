"""sensor_msgs/Image, CompressedImage and CameraInfo <-> numpy, with numpy and OpenCV (no cv_bridge).

Every input is validated; a bad message raises `ImageConversionError` whose text names the problem
(unknown encoding, data size that does not match the encoding, empty data, bad K), never a numpy
traceback. Images come out as (H, W, 3) uint8 RGB, the model's input.
"""

from __future__ import annotations

import array

import cv2
import numpy as np

# encoding -> (channels, bytes per channel, conversion to RGB or None for rgb8 itself)
_ENCODINGS: dict[str, tuple[int, int, int | None]] = {
    "rgb8": (3, 1, None),
    "bgr8": (3, 1, cv2.COLOR_BGR2RGB),
    "rgba8": (4, 1, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, 1, cv2.COLOR_BGRA2RGB),
    "mono8": (1, 1, cv2.COLOR_GRAY2RGB),
    "8UC1": (1, 1, cv2.COLOR_GRAY2RGB),
    "8UC3": (3, 1, cv2.COLOR_BGR2RGB),  # OpenCV's default channel order
    "rgb16": (3, 2, None),
    "bgr16": (3, 2, cv2.COLOR_BGR2RGB),
    "rgba16": (4, 2, cv2.COLOR_RGBA2RGB),
    "bgra16": (4, 2, cv2.COLOR_BGRA2RGB),
    "mono16": (1, 2, cv2.COLOR_GRAY2RGB),
    "16UC1": (1, 2, cv2.COLOR_GRAY2RGB),
    # YUV 4:2:2, two bytes per pixel: "yuv422" is UYVY and "yuv422_yuy2" is YUYV in ROS
    "uyvy": (2, 1, cv2.COLOR_YUV2RGB_UYVY),
    "yuv422": (2, 1, cv2.COLOR_YUV2RGB_UYVY),
    "yuyv": (2, 1, cv2.COLOR_YUV2RGB_YUY2),
    "yuv422_yuy2": (2, 1, cv2.COLOR_YUV2RGB_YUY2),
}
SUPPORTED_ENCODINGS: tuple[str, ...] = tuple(_ENCODINGS)

# RGB -> encoding, for publishing (debug image)
_FROM_RGB: dict[str, int | None] = {
    "rgb8": None,
    "bgr8": cv2.COLOR_RGB2BGR,
    "rgba8": cv2.COLOR_RGB2RGBA,
    "bgra8": cv2.COLOR_RGB2BGRA,
    "mono8": cv2.COLOR_RGB2GRAY,
}


class ImageConversionError(ValueError):
    """A message that cannot be turned into an image or a camera matrix; the text says why."""


def _buffer(data) -> np.ndarray:
    """A zero-copy uint8 view of a message's data field (array.array, bytes, list)."""
    if isinstance(data, array.array | bytes | bytearray | memoryview):
        return np.frombuffer(data, dtype=np.uint8)
    return np.asarray(data, dtype=np.uint8)


def image_to_rgb(msg) -> np.ndarray:
    """A sensor_msgs/Image as an (H, W, 3) uint8 RGB array (a copy; the message is not kept)."""
    encoding = str(msg.encoding)
    key = encoding if encoding in _ENCODINGS else encoding.lower()
    if key not in _ENCODINGS:
        raise ImageConversionError(
            f"unknown image encoding {encoding!r} (supported: {', '.join(SUPPORTED_ENCODINGS)})")
    channels, itemsize, code = _ENCODINGS[key]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ImageConversionError(f"image size {width}x{height} is empty")
    data = _buffer(msg.data)
    if data.size == 0:
        raise ImageConversionError(f"{encoding} image {width}x{height} has empty data")
    if channels == 2 and width % 2:
        raise ImageConversionError(f"{encoding} (YUV 4:2:2) needs an even width, got {width}")
    row_bytes = width * channels * itemsize
    if step < row_bytes:
        raise ImageConversionError(
            f"step {step} is smaller than a {encoding} row of width {width} ({row_bytes} bytes)")
    if data.size != step * height:
        raise ImageConversionError(
            f"wrong data size for {encoding} {width}x{height} with step {step}: "
            f"expected {step * height} bytes, got {data.size}")
    rows = data.reshape(height, step)[:, :row_bytes]  # drop row padding (a view)
    if itemsize == 2:
        order = ">" if msg.is_bigendian else "<"
        pixels16 = np.ascontiguousarray(rows).view(f"{order}u2").reshape(height, width, channels)
        pixels = (pixels16 >> 8).astype(np.uint8)
    else:
        pixels = rows.reshape(height, width, channels)
    if code is None:
        return np.array(pixels, dtype=np.uint8, order="C", copy=True)
    src = pixels if channels > 1 else pixels[:, :, 0]
    return cv2.cvtColor(np.ascontiguousarray(src), code)


def compressed_to_rgb(msg) -> np.ndarray:
    """A sensor_msgs/CompressedImage (jpeg, png, ...) as (H, W, 3) uint8 RGB."""
    data = _buffer(msg.data)
    fmt = str(msg.format) or "<no format>"
    if data.size == 0:
        raise ImageConversionError(f"compressed image ({fmt}) has empty data")
    decoded = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if decoded is None or decoded.ndim != 3:
        raise ImageConversionError(f"compressed image ({fmt}, {data.size} bytes) could not be decoded")
    return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)


def rgb_to_image(rgb: np.ndarray, header, encoding: str = "rgb8"):
    """An (H, W, 3) uint8 RGB array as a sensor_msgs/Image (header copied) in `encoding`."""
    from sensor_msgs.msg import Image

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ImageConversionError(f"expected an (H, W, 3) uint8 RGB array, got {rgb.shape} {rgb.dtype}")
    if encoding not in _FROM_RGB:
        raise ImageConversionError(
            f"cannot publish encoding {encoding!r} (supported: {', '.join(_FROM_RGB)})")
    code = _FROM_RGB[encoding]
    out = np.ascontiguousarray(rgb if code is None else cv2.cvtColor(rgb, code))
    msg = Image()
    msg.header = header
    msg.height, msg.width = int(out.shape[0]), int(out.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(out.strides[0])
    msg.data = array.array("B", out.tobytes())
    return msg


def camera_info_to_K(msg) -> np.ndarray:
    """The (3, 3) pinhole matrix of a sensor_msgs/CameraInfo, validated."""
    values = np.asarray(msg.k, dtype=np.float64)
    if values.size != 9:
        raise ImageConversionError(f"camera_info K has {values.size} values, expected 9")
    K = values.reshape(3, 3)
    if not np.all(np.isfinite(K)):
        raise ImageConversionError(f"camera_info K has non-finite values: {K.reshape(-1).tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ImageConversionError(
            f"camera_info K has non-positive focal lengths fx={K[0, 0]}, fy={K[1, 1]} "
            "(an all-zero K means uncalibrated)")
    if K[2, 0] != 0 or K[2, 1] != 0 or not K[2, 2] > 0:
        raise ImageConversionError(f"camera_info K last row must be [0, 0, 1], got {K[2].tolist()}")
    return K / K[2, 2]
