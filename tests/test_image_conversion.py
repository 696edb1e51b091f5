"""Image / CompressedImage / CameraInfo conversion without cv_bridge: encodings, padding, endianness,
and the validation errors that name the problem."""

from __future__ import annotations

import array

import cv2
import numpy as np
import pytest

pytest.importorskip("sensor_msgs.msg")

from ros_helpers import camera_info_msg, image_msg
from sensor_msgs.msg import CompressedImage
from std_msgs.msg import Header

from motpose_ros.runtime.image_conversion import (
    ImageConversionError,
    camera_info_to_K,
    compressed_to_rgb,
    image_to_rgb,
    rgb_to_image,
)

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, size=(6, 8, 3), dtype=np.uint8)


@pytest.mark.parametrize(("encoding", "layout"), [
    ("rgb8", lambda a: a),
    ("bgr8", lambda a: a[:, :, ::-1]),
    ("rgba8", lambda a: np.dstack([a, np.full(a.shape[:2], 7, np.uint8)])),
    ("bgra8", lambda a: np.dstack([a[:, :, ::-1], np.full(a.shape[:2], 9, np.uint8)])),
    ("8UC3", lambda a: a[:, :, ::-1]),
])
@pytest.mark.parametrize("padding", [0, 5])
def test_color_encodings_to_rgb(encoding, layout, padding):
    data = layout(RGB)
    msg = image_msg(data, encoding, step=data.shape[1] * data.shape[2] + padding)
    out = image_to_rgb(msg)
    assert out.dtype == np.uint8 and out.shape == (6, 8, 3) and out.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(out, RGB)


def test_mono8_with_padding():
    gray = RGB[:, :, 0].copy()
    out = image_to_rgb(image_msg(gray[:, :, None], "mono8", step=8 + 3))
    for c in range(3):
        np.testing.assert_array_equal(out[:, :, c], gray)


@pytest.mark.parametrize("bigendian", [False, True])
def test_16_bit_respects_endianness(bigendian):
    values = RNG.integers(0, 65536, size=(6, 8, 3)).astype(np.uint16)
    raw = values.astype(">u2" if bigendian else "<u2")
    msg = image_msg(raw.view(np.uint8).reshape(6, 8, 6), "rgb16", step=8 * 6 + 2, is_bigendian=bigendian)
    np.testing.assert_array_equal(image_to_rgb(msg), (values >> 8).astype(np.uint8))
    # the same bytes read with the wrong flag give a different image: the flag is honoured
    msg.is_bigendian = int(not bigendian)
    assert not np.array_equal(image_to_rgb(msg), (values >> 8).astype(np.uint8))


def _yuv422(y: np.ndarray, u: np.ndarray, v: np.ndarray, order: str) -> np.ndarray:
    """Packed 4:2:2 bytes (H, W, 2) from Y (H, W) and U, V (H, W/2)."""
    h, w = y.shape
    out = np.zeros((h, w // 2, 4), np.uint8)
    if order == "uyvy":
        out[..., 0], out[..., 1], out[..., 2], out[..., 3] = u, y[:, 0::2], v, y[:, 1::2]
    else:
        out[..., 0], out[..., 1], out[..., 2], out[..., 3] = y[:, 0::2], u, y[:, 1::2], v
    return out.reshape(h, w, 2)


@pytest.mark.parametrize(("encoding", "order"), [
    ("uyvy", "uyvy"), ("yuv422", "uyvy"), ("yuyv", "yuyv"), ("yuv422_yuy2", "yuyv")])
def test_yuv422_encodings(encoding, order):
    h, w = 4, 8
    y = np.tile(np.linspace(40, 220, w).astype(np.uint8), (h, 1))
    neutral = np.full((h, w // 2), 128, np.uint8)
    gray = image_to_rgb(image_msg(_yuv422(y, neutral, neutral, order), encoding, step=w * 2 + 4))
    assert gray.shape == (h, w, 3)
    assert np.all(gray[..., 0] == gray[..., 1]) and np.all(gray[..., 1] == gray[..., 2])  # no chroma
    assert np.all(np.diff(gray[0, :, 0].astype(int)) > 0)  # brightness follows Y
    red_v = np.full((h, w // 2), 220, np.uint8)
    mid_y = np.full((h, w), 120, np.uint8)
    reddish = image_to_rgb(image_msg(_yuv422(mid_y, neutral, red_v, order), encoding))
    assert np.all(reddish[..., 0].astype(int) > reddish[..., 2].astype(int) + 50)  # V is the red difference


def test_uyvy_and_yuyv_agree_on_the_same_pixels():
    h, w = 4, 6
    y = RNG.integers(16, 236, size=(h, w), dtype=np.uint8)
    u = RNG.integers(16, 241, size=(h, w // 2), dtype=np.uint8)
    v = RNG.integers(16, 241, size=(h, w // 2), dtype=np.uint8)
    a = image_to_rgb(image_msg(_yuv422(y, u, v, "uyvy"), "uyvy"))
    b = image_to_rgb(image_msg(_yuv422(y, u, v, "yuyv"), "yuyv"))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(("change", "words"), [
    (lambda m: setattr(m, "encoding", "bayer_wxyz8"), "unknown image encoding"),
    (lambda m: setattr(m, "data", array.array("B", bytes(10))), "wrong data size"),
    (lambda m: setattr(m, "data", array.array("B")), "empty data"),
    (lambda m: setattr(m, "encoding", "rgba8"), "step"),  # rows of rgba8 are longer than this step
    (lambda m: setattr(m, "height", 0), "empty"),
])
def test_bad_images_name_the_problem(change, words):
    msg = image_msg(RGB, "rgb8")
    change(msg)
    with pytest.raises(ImageConversionError, match=words):
        image_to_rgb(msg)


def test_odd_width_yuv_is_rejected():
    msg = image_msg(np.zeros((2, 3, 2), np.uint8), "uyvy")
    with pytest.raises(ImageConversionError, match="even width"):
        image_to_rgb(msg)


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_compressed_round_trip(ext):
    smooth = np.zeros((32, 48, 3), np.uint8)
    smooth[..., 0] = 200
    smooth[..., 1] = np.linspace(0, 255, 48).astype(np.uint8)
    ok, buf = cv2.imencode(ext, cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR))
    assert ok
    msg = CompressedImage(format=ext[1:], data=array.array("B", buf.tobytes()))
    out = compressed_to_rgb(msg)
    assert out.shape == smooth.shape
    assert np.abs(out.astype(int) - smooth.astype(int)).max() <= (0 if ext == ".png" else 12)


def test_bad_compressed_images():
    with pytest.raises(ImageConversionError, match="empty data"):
        compressed_to_rgb(CompressedImage(format="jpeg"))
    with pytest.raises(ImageConversionError, match="could not be decoded"):
        compressed_to_rgb(CompressedImage(format="jpeg", data=array.array("B", b"not a jpeg at all")))


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_rgb_to_image_round_trip(encoding):
    header = Header(frame_id="cam")
    header.stamp.sec, header.stamp.nanosec = 12, 345
    msg = rgb_to_image(RGB, header, encoding)
    assert msg.header.frame_id == "cam" and msg.header.stamp.sec == 12 and msg.header.stamp.nanosec == 345
    assert (msg.width, msg.height, msg.encoding) == (8, 6, encoding)
    assert len(msg.data) == msg.step * msg.height
    np.testing.assert_array_equal(image_to_rgb(msg), RGB)


def test_rgb_to_image_rejects_bad_input():
    with pytest.raises(ImageConversionError, match="uint8 RGB"):
        rgb_to_image(np.zeros((4, 4), np.uint8), Header())
    with pytest.raises(ImageConversionError, match="cannot publish"):
        rgb_to_image(RGB, Header(), "yuv422")


K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])


def test_camera_info_to_K():
    np.testing.assert_allclose(camera_info_to_K(camera_info_msg(K, 640, 480)), K)


@pytest.mark.parametrize(("k", "words"), [
    (np.where(np.eye(3, dtype=bool), np.nan, K), "non-finite"),
    (np.zeros((3, 3)), "non-positive focal"),
    (np.array([[600.0, 0, 320], [0, 600, 240], [1, 0, 1]]), "last row"),
    (np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, -1]]), "last row"),  # would flip the focal signs
])
def test_bad_camera_info(k, words):
    msg = camera_info_msg(K, 640, 480)
    msg.k = [float(v) for v in k.reshape(9)]
    with pytest.raises(ImageConversionError, match=words):
        camera_info_to_K(msg)
