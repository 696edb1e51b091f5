"""Convert SynPick-format sequences (real or generated) into rosbag2 MCAP bags, one bag per sequence.

Topics (all stamped at the sequence's frame rate from a chosen start time, frame_id
`camera_color_optical_frame`, log time = header stamp):
- `/camera/color/image_raw` (sensor_msgs/Image rgb8) or, compressed, `/camera/color/image_raw/compressed`
  (sensor_msgs/CompressedImage carrying the source JPEG / PNG bytes unchanged);
- `/camera/color/camera_info` (K of the image, no distortion, P = [K | 0]);
- `/ground_truth/detections` (vision_msgs/Detection3DArray): per object class_id = object name,
  score 1, the model-to-camera pose in metres, box size from the catalogue, id `<obj_id>-<n>` (n counts
  earlier instances of the same object in the frame);
- `/ground_truth/detections_2d` (vision_msgs/Detection2DArray), parallel to the 3-D list: the visible box
  (BOP bbox_visib) and, as the hypothesis score, the visible fraction (BOP visib_fract).
The bag's metadata custom_data records split, scene_id, fps and start time, so a replay can
recover BOP scene and image ids.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from motpose_core.catalog import ObjectCatalog, load_catalog
from motpose_core.data.types import Frame, ObjectAnnotation, Sequence
from motpose_core.geometry import scale_intrinsics
from motpose_ros.offline.bag.reader import GROUND_TRUTH_2D_TOPIC, GROUND_TRUTH_TOPIC
from motpose_ros.offline.bag.typestore import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    DETECTION_2D_ARRAY,
    DETECTION_3D_ARRAY,
    IMAGE,
    typestore,
)
from motpose_ros.offline.bag.writer import AtomicBagWriter, check_destination

IMAGE_TOPIC = "/camera/color/image_raw"
COMPRESSED_TOPIC = f"{IMAGE_TOPIC}/compressed"
CAMERA_INFO_TOPIC = "/camera/color/camera_info"
FRAME_ID = "camera_color_optical_frame"
DEFAULT_START_TIME = "1700000000"
META_PREFIX = "motpose."


class ConvertError(ValueError):
    """A sequence cannot be converted; the message names the file and the problem."""


def parse_start_time(text: str) -> int:
    """Seconds since the epoch as text (exact decimal) -> nanoseconds."""
    try:
        value = Decimal(text)
    except InvalidOperation as exc:
        raise ConvertError(f"--start-time: not a number of seconds: {text!r}") from exc
    if not value.is_finite() or value < 0:
        raise ConvertError(f"--start-time: must be a non-negative number of seconds, got {text!r}")
    return int(value * 1_000_000_000)


def frame_stamp_ns(im_id: int, fps: float, start_ns: int) -> int:
    return start_ns + round(im_id * 1e9 / fps)


def frame_im_id(stamp_ns: int, fps: float, start_ns: int) -> int:
    """Inverse of `frame_stamp_ns`."""
    return round((stamp_ns - start_ns) * fps / 1e9)


# ---- message builders (rosbags types) ----


def _t(name: str):
    return typestore().types[name]


def _header(stamp_ns: int):
    time = _t("builtin_interfaces/msg/Time")(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    return _t("std_msgs/msg/Header")(stamp=time, frame_id=FRAME_ID)


def _pose(R: np.ndarray, t: np.ndarray):
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    point = _t("geometry_msgs/msg/Point")(x=float(t[0]), y=float(t[1]), z=float(t[2]))
    quat = _t("geometry_msgs/msg/Quaternion")(x=float(x), y=float(y), z=float(z), w=float(w))
    return _t("geometry_msgs/msg/Pose")(position=point, orientation=quat)


def camera_info_msg(stamp_ns: int, K: np.ndarray, size: tuple[int, int]):
    K = np.asarray(K, dtype=np.float64)
    P = np.concatenate([K, np.zeros((3, 1))], axis=1)
    roi = _t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _t(CAMERA_INFO)(
        header=_header(stamp_ns),
        height=int(size[1]),
        width=int(size[0]),
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=K.reshape(9).copy(),
        r=np.eye(3).reshape(9),
        p=P.reshape(12),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def image_msg(stamp_ns: int, rgb: np.ndarray):
    h, w = rgb.shape[:2]
    return _t(IMAGE)(
        header=_header(stamp_ns),
        height=h,
        width=w,
        encoding="rgb8",
        is_bigendian=0,
        step=w * 3,
        data=np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1),
    )


def compressed_msg(stamp_ns: int, data: bytes, fmt: str):
    return _t(COMPRESSED_IMAGE)(
        header=_header(stamp_ns), format=fmt, data=np.frombuffer(data, dtype=np.uint8)
    )


def _instance_ids(objects: list[ObjectAnnotation]) -> list[str]:
    seen: dict[int, int] = {}
    ids = []
    for obj in objects:
        n = seen.get(obj.obj_id, 0)
        seen[obj.obj_id] = n + 1
        ids.append(f"{obj.obj_id}-{n}")
    return ids


def ground_truth_msgs(stamp_ns: int, objects: list[ObjectAnnotation], catalog: ObjectCatalog):
    """(Detection3DArray, Detection2DArray) of one frame's objects."""
    hyp, hyp_pose = _t("vision_msgs/msg/ObjectHypothesis"), _t("vision_msgs/msg/ObjectHypothesisWithPose")
    pwc, vec = _t("geometry_msgs/msg/PoseWithCovariance"), _t("geometry_msgs/msg/Vector3")
    det3, det2 = _t("vision_msgs/msg/Detection3D"), _t("vision_msgs/msg/Detection2D")
    box3, box2 = _t("vision_msgs/msg/BoundingBox3D"), _t("vision_msgs/msg/BoundingBox2D")
    pose2, point2 = _t("vision_msgs/msg/Pose2D"), _t("vision_msgs/msg/Point2D")
    dets3, dets2 = [], []
    for obj, inst in zip(objects, _instance_ids(objects), strict=True):
        info = catalog[obj.obj_id]
        pose = _pose(obj.R, obj.t)
        size = info.size_m
        result = hyp_pose(
            hypothesis=hyp(class_id=info.name, score=1.0), pose=pwc(pose=pose, covariance=np.zeros(36))
        )
        bbox = box3(center=pose, size=vec(x=float(size[0]), y=float(size[1]), z=float(size[2])))
        dets3.append(det3(header=_header(stamp_ns), results=[result], bbox=bbox, id=inst))
        x, y, w, h = (float(v) for v in obj.bbox_visib)
        visib = hyp_pose(
            hypothesis=hyp(class_id=info.name, score=float(obj.visib_fract)),
            pose=pwc(pose=_pose(np.eye(3), np.zeros(3)), covariance=np.zeros(36)),
        )
        center = pose2(position=point2(x=x + w / 2.0, y=y + h / 2.0), theta=0.0)
        dets2.append(
            det2(
                header=_header(stamp_ns),
                results=[visib],
                bbox=box2(center=center, size_x=w, size_y=h),
                id=inst,
            )
        )
    return (
        _t(DETECTION_3D_ARRAY)(header=_header(stamp_ns), detections=dets3),
        _t(DETECTION_2D_ARRAY)(header=_header(stamp_ns), detections=dets2),
    )


def annotations_from_msgs(det3d, det2d, catalog: ObjectCatalog) -> list[ObjectAnnotation]:
    """Ground truth of one frame rebuilt from its Detection3DArray (and the parallel 2-D array if any).

    Without the 2-D array the visible box is unknown (zeros) and the visible fraction is 1.
    """
    extra = {d.id: d for d in det2d.detections} if det2d is not None else {}
    objects = []
    for det in det3d.detections:
        if not det.results:
            continue
        obj_id = catalog.resolve(det.results[0].hypothesis.class_id)
        pose = det.results[0].pose.pose
        q = pose.orientation
        R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        t = np.array([pose.position.x, pose.position.y, pose.position.z])
        bbox_visib, visib = np.zeros(4), 1.0
        if det.id in extra:
            d2 = extra[det.id]
            w, h = d2.bbox.size_x, d2.bbox.size_y
            bbox_visib = np.array(
                [d2.bbox.center.position.x - w / 2.0, d2.bbox.center.position.y - h / 2.0, w, h]
            )
            visib = float(d2.results[0].hypothesis.score) if d2.results else 1.0
        objects.append(ObjectAnnotation(obj_id, R, t, np.zeros(4), bbox_visib, visib))
    return objects


# ---- conversion ----


@dataclass(frozen=True)
class ConvertedBag:
    path: Path
    frames: int


def _load_frame(frame: Frame, compressed: bool) -> tuple[np.ndarray, bytes | None, str]:
    """(RGB image, encoded bytes to store or None, format)."""
    path = Path(frame.image_path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConvertError(f"{path}: cannot read the image ({exc})") from exc
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ConvertError(f"{path}: not a readable image")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if not compressed:
        return rgb, None, "rgb8"
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        return rgb, data, "jpeg"
    if suffix == ".png":
        return rgb, data, "png"
    ok, enc = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise ConvertError(f"{path}: JPEG encoding failed")
    return rgb, enc.tobytes(), "jpeg"


def _frame_K(frame: Frame, size: tuple[int, int]) -> np.ndarray:
    if tuple(frame.image_size) == size:
        return np.asarray(frame.K, dtype=np.float64)
    return scale_intrinsics(frame.K, size[0] / frame.image_size[0], size[1] / frame.image_size[1])


def sequence_records(
    seq: Sequence, catalog: ObjectCatalog, compressed: bool, start_ns: int
) -> Iterator[list[tuple[str, str, int, object]]]:
    """Per frame, the (topic, msgtype, log time ns, message) records to write."""
    for frame in seq.frames:
        stamp = frame_stamp_ns(frame.im_id, seq.fps, start_ns)
        rgb, data, fmt = _load_frame(frame, compressed)
        size = (rgb.shape[1], rgb.shape[0])
        if data is None:
            image = (IMAGE_TOPIC, IMAGE, stamp, image_msg(stamp, rgb))
        else:
            image = (COMPRESSED_TOPIC, COMPRESSED_IMAGE, stamp, compressed_msg(stamp, data, fmt))
        det3, det2 = ground_truth_msgs(stamp, frame.objects, catalog)
        yield [
            image,
            (CAMERA_INFO_TOPIC, CAMERA_INFO, stamp, camera_info_msg(stamp, _frame_K(frame, size), size)),
            (GROUND_TRUTH_TOPIC, DETECTION_3D_ARRAY, stamp, det3),
            (GROUND_TRUTH_2D_TOPIC, DETECTION_2D_ARRAY, stamp, det2),
        ]


def bag_name(seq: Sequence) -> str:
    return f"{seq.split or 'seq'}_{seq.scene_id:06d}"


def convert_sequence(
    seq: Sequence,
    out: Path,
    catalog: ObjectCatalog,
    compressed: bool = False,
    start_ns: int = 0,
    overwrite: bool = False,
    progress: bool = True,
) -> ConvertedBag:
    """Write one sequence as the bag folder `out`; returns the number of frames written."""
    if not seq.frames:
        raise ConvertError(f"{seq.path}: the sequence has no frames")
    custom = {
        f"{META_PREFIX}split": str(seq.split),
        f"{META_PREFIX}scene_id": str(seq.scene_id),
        f"{META_PREFIX}fps": repr(float(seq.fps)),
        f"{META_PREFIX}start_ns": str(start_ns),
        f"{META_PREFIX}source": "/".join(Path(seq.path).parts[-2:]),
    }
    frames = 0
    with AtomicBagWriter(out, overwrite=overwrite, custom_data=custom) as bag:
        records = sequence_records(seq, catalog, compressed, start_ns)
        for frame_records in tqdm(
            records, total=len(seq.frames), desc=out.name, unit="frame", disable=not progress
        ):
            for topic, msgtype, stamp, msg in frame_records:
                bag.write_msg(topic, msgtype, stamp, msg)
            frames += 1
    return ConvertedBag(out, frames)


def convert(
    root: str | Path,
    out_dir: str | Path,
    compressed: bool = False,
    start_ns: int = 0,
    catalog: ObjectCatalog | None = None,
    name: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> list[ConvertedBag]:
    """Convert every sequence under `root` (a sequence or split dir) into `out_dir/<split>_<scene>`.

    `name` names the bag instead when `root` holds exactly one sequence. Bags are checked for
    existing destinations before anything is written.
    """
    from motpose_core.data.reader import find_sequences, read_sequence

    catalog = catalog or load_catalog()
    paths = find_sequences(Path(root))
    if not paths:
        raise ConvertError(f"{root}: no SynPick / BOP sequence found (expected scene_gt.json and rgb/)")
    if name is not None and len(paths) != 1:
        raise ConvertError(f"--name: {root} holds {len(paths)} sequences, --name needs exactly one")
    sequences = [read_sequence(p, catalog=catalog) for p in paths]
    outs = [Path(out_dir) / (name or bag_name(s)) for s in sequences]
    if len(set(outs)) != len(outs):
        raise ConvertError(
            f"{root}: several sequences map to the same bag name; convert the splits one by one"
        )
    for out in outs:
        check_destination(out, overwrite)
    return [
        convert_sequence(s, o, catalog, compressed, start_ns, overwrite, progress)
        for s, o in zip(sequences, outs, strict=True)
    ]
