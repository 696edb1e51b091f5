"""Read SynPick and BOP (YCB-V) sequences from disk into `Sequence` / `Frame` / `ObjectAnnotation`.

A sequence folder holds rgb/, scene_gt.json, scene_camera.json and scene_gt_info.json (depth/ and
mask_visib/ when present). Frame keys may be unpadded ("12") or padded ("000012"). Translations are
converted from millimetres to metres; the gripper (obj_id 22) is never a target. Every problem with
the input raises `DataError` naming the file and what is wrong with it.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from motpose_core.catalog import ObjectCatalog, load_catalog
from motpose_core.data.types import Frame, ObjectAnnotation, Sequence
from motpose_core.geometry import is_rotation, scale_intrinsics

IMAGE_DIRS = ("rgb", "gray")
IMAGE_EXTS = (".jpg", ".png", ".jpeg", ".tif")
VISIB_EPS = 1e-6


class DataError(ValueError):
    """Malformed dataset input; the message names the file and the problem."""


@lru_cache(maxsize=1)
def _default_catalog() -> ObjectCatalog:
    return load_catalog()


def find_sequences(root: str | Path) -> list[Path]:
    """Sequence folders under `root`: a sequence itself, a split folder or a dataset folder."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    if (root / "scene_gt.json").is_file():
        return [root]
    found = sorted(d for d in root.iterdir() if d.is_dir() and (d / "scene_gt.json").is_file())
    if not found:
        for split in sorted(d for d in root.iterdir() if d.is_dir()):
            found += sorted(d for d in split.iterdir() if d.is_dir() and (d / "scene_gt.json").is_file())
    if not found:
        raise DataError(f"{root}: no sequences found (a sequence folder holds scene_gt.json)")
    return found


def read_split(root: str | Path, min_visib: float = 0.0,
               catalog: ObjectCatalog | None = None) -> list[Sequence]:
    """Every sequence under `root` (see `find_sequences`)."""
    return [read_sequence(path, min_visib=min_visib, catalog=catalog) for path in find_sequences(root)]


def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise DataError(f"{path}: missing")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected an object keyed by frame id, got {type(data).__name__}")
    return data


def _frame_ids(data: dict, path: Path) -> dict[int, str]:
    """im_id -> the key as written (unpadded or zero-padded decimal)."""
    ids: dict[int, str] = {}
    for key in data:
        if not key.strip().isdigit():
            raise DataError(f"{path}: frame key {key!r} is not a decimal frame number")
        im_id = int(key)
        if im_id in ids:
            raise DataError(f"{path}: frame {im_id} appears twice ({ids[im_id]!r} and {key!r})")
        ids[im_id] = key
    return ids


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _numbers(value: object, count: int, where: str, field: str) -> np.ndarray:
    if not isinstance(value, list | tuple) or len(value) != count:
        raise DataError(f"{where}: '{field}' must be a list of {count} numbers")
    if not all(_is_number(v) for v in value):
        raise DataError(f"{where}: '{field}' must hold numbers only")
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{where}: '{field}' holds a non-finite value")
    return arr


def _field(entry: object, key: str, where: str):
    if not isinstance(entry, dict):
        raise DataError(f"{where}: expected an object, got {type(entry).__name__}")
    if key not in entry:
        raise DataError(f"{where}: missing '{key}'")
    return entry[key]


def _camera(entry: object, where: str) -> tuple[np.ndarray, float]:
    K = _numbers(_field(entry, "cam_K", where), 9, where, "cam_K").reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise DataError(f"{where}: 'cam_K' is not a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1]")
    scale = entry.get("depth_scale", 1.0)
    if not _is_number(scale) or not math.isfinite(scale) or scale <= 0:
        raise DataError(f"{where}: 'depth_scale' must be a positive number")
    return K, float(scale)


def _annotation(gt: object, info: object, gt_where: str, info_where: str) -> tuple[int, ObjectAnnotation]:
    obj_id = _field(gt, "obj_id", gt_where)
    if not isinstance(obj_id, int) or isinstance(obj_id, bool):
        raise DataError(f"{gt_where}: 'obj_id' must be an integer")
    R = _numbers(_field(gt, "cam_R_m2c", gt_where), 9, gt_where, "cam_R_m2c").reshape(3, 3)
    if not is_rotation(R):
        raise DataError(f"{gt_where}: 'cam_R_m2c' is not a rotation matrix (orthonormal, det +1)")
    t = _numbers(_field(gt, "cam_t_m2c", gt_where), 3, gt_where, "cam_t_m2c") / 1000.0
    bbox_obj = _numbers(_field(info, "bbox_obj", info_where), 4, info_where, "bbox_obj")
    bbox_visib = _numbers(_field(info, "bbox_visib", info_where), 4, info_where, "bbox_visib")
    visib = _field(info, "visib_fract", info_where)
    if not _is_number(visib) or not -VISIB_EPS <= visib <= 1 + VISIB_EPS:
        raise DataError(f"{info_where}: 'visib_fract' must be a number in [0, 1], got {visib!r}")
    px = info.get("px_count_visib", 0)
    if not isinstance(px, int) or isinstance(px, bool) or px < 0:
        raise DataError(f"{info_where}: 'px_count_visib' must be a non-negative integer")
    return obj_id, ObjectAnnotation(obj_id, R, t, bbox_obj, bbox_visib, float(min(max(visib, 0.0), 1.0)), px)


def _listing(folder: Path) -> dict[str, Path]:
    """name -> path of the files in `folder` (empty when it does not exist); one directory read."""
    return {f.name: f for f in folder.iterdir()} if folder.is_dir() else {}


def _image_files(path: Path) -> dict[int, Path]:
    for name in IMAGE_DIRS:
        if (path / name).is_dir():
            files = {}
            for f in (path / name).iterdir():
                if f.suffix.lower() in IMAGE_EXTS and f.stem.isdigit():
                    files[int(f.stem)] = f
            return files
    raise DataError(f"{path}: no image folder ({' or '.join(IMAGE_DIRS)}/)")


def _image_size(path: Path) -> tuple[int, int]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DataError(f"{path}: not a readable image")
    return int(image.shape[1]), int(image.shape[0])


def read_sequence(path: str | Path, split: str | None = None, min_visib: float = 0.0,
                  catalog: ObjectCatalog | None = None) -> Sequence:
    """Load one sequence folder. Objects under `min_visib` and the gripper are left out of the frames.

    `split` defaults to the parent folder's name; the scene id is the folder's name (digits).
    """
    path = Path(path)
    if not path.is_dir():
        raise DataError(f"{path}: not a sequence folder")
    if not path.name.isdigit():
        raise DataError(f"{path}: a sequence folder is named by its scene id (digits, e.g. 000012)")
    catalog = catalog or _default_catalog()
    gt_path, cam_path, info_path = (path / f"{n}.json" for n in ("scene_gt", "scene_camera", "scene_gt_info"))
    scene_gt, scene_camera, scene_info = _load_json(gt_path), _load_json(cam_path), _load_json(info_path)
    gt_ids = _frame_ids(scene_gt, gt_path)
    cam_ids, info_ids = _frame_ids(scene_camera, cam_path), _frame_ids(scene_info, info_path)
    images = _image_files(path)
    depths = _listing(path / "depth")
    masks = _listing(path / "mask_visib")
    frames: list[Frame] = []
    size: tuple[int, int] | None = None
    for im_id in sorted(gt_ids):
        for ids, file in ((cam_ids, cam_path), (info_ids, info_path)):
            if im_id not in ids:
                raise DataError(f"{file}: no entry for frame {im_id} (present in {gt_path.name})")
        if im_id not in images:
            raise DataError(f"{path / 'rgb' / f'{im_id:06d}.jpg'}: missing image for frame {im_id}")
        K, depth_scale = _camera(scene_camera[cam_ids[im_id]], f"{cam_path}: frame {im_id}")
        gts, infos = scene_gt[gt_ids[im_id]], scene_info[info_ids[im_id]]
        for data, file in ((gts, gt_path), (infos, info_path)):
            if not isinstance(data, list):
                raise DataError(f"{file}: frame {im_id}: expected a list of objects")
        if len(gts) != len(infos):
            raise DataError(f"{info_path}: frame {im_id} lists {len(infos)} objects but {gt_path.name} "
                            f"lists {len(gts)} (the lists must be parallel)")
        if size is None:
            size = _image_size(images[im_id])
        objects = []
        for k, (gt, info) in enumerate(zip(gts, infos, strict=True)):
            obj_id, ann = _annotation(gt, info, f"{gt_path}: frame {im_id} entry {k}",
                                      f"{info_path}: frame {im_id} entry {k}")
            if obj_id == catalog.gripper_id:
                continue
            if obj_id not in catalog.ids:
                raise DataError(f"{gt_path}: frame {im_id} entry {k}: unknown obj_id {obj_id} "
                                f"(catalogue {catalog.source} has 1..{catalog.num_classes})")
            if ann.visib_fract < min_visib:
                continue
            mask_name = f"{im_id:06d}_{k:06d}.png"
            ann.mask_path, ann.gt_index = masks.get(mask_name), k
            objects.append(ann)
        depth = depths.get(f"{im_id:06d}.png")
        frames.append(Frame(int(path.name), im_id, images[im_id], K, size, depth_scale, depth, objects))
    if not frames:
        raise DataError(f"{gt_path}: no frames")
    return Sequence(path, split if split is not None else path.parent.name, int(path.name), frames)


def load_image(frame: Frame, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of a frame, resized to `size` = (W, H) when given."""
    image = cv2.imread(str(frame.image_path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{frame.image_path}: not a readable image")
    h, w = image.shape[:2]
    if (w, h) != tuple(frame.image_size):
        raise DataError(f"{frame.image_path}: image is {w}x{h} but its camera (cam_K) is for "
                        f"{frame.image_size[0]}x{frame.image_size[1]} (the sequence's first image)")
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if size is not None and tuple(size) != (w, h):
        shrink = size[0] < w or size[1] < h
        image = cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return image


def frame_K(frame: Frame, size: tuple[int, int] | None = None) -> np.ndarray:
    """The frame's (3, 3) K for its image resized to `size` = (W, H) (as on disk when None)."""
    w, h = frame.image_size
    if size is None or tuple(size) == (w, h):
        return np.array(frame.K, dtype=np.float64, copy=True)
    return scale_intrinsics(frame.K, size[0] / w, size[1] / h)


def load_depth(frame: Frame) -> np.ndarray:
    """(H, W) float32 depth in metres (0 where invalid): png value * depth_scale / 1000."""
    if frame.depth_path is None:
        expected = frame.image_path.parent.parent / "depth" / f"{frame.im_id:06d}.png"
        raise DataError(f"{expected}: missing depth image of frame {frame.im_id}")
    depth = cv2.imread(str(frame.depth_path), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.ndim != 2:
        raise DataError(f"{frame.depth_path}: not a single-channel depth image")
    return depth.astype(np.float32) * np.float32(frame.depth_scale / 1000.0)


def load_mask(annotation: ObjectAnnotation) -> np.ndarray:
    """(H, W) bool visible mask of one object (mask_visib/, any non-zero pixel)."""
    if annotation.mask_path is None:
        entry = "" if annotation.gt_index is None else f" (scene_gt entry {annotation.gt_index})"
        raise DataError(f"object {annotation.obj_id}{entry}: no visible mask on disk")
    mask = cv2.imread(str(annotation.mask_path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise DataError(f"{annotation.mask_path}: not a readable mask image")
    return mask > 0
