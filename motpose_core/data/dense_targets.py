"""Per-pixel targets for the dense head (a convergence aid, not in the paper): class and normalised
object coordinates on the grid of the head's feature map, from depth + mask_visib + the GT pose.

Grid: a feature map of stride s over a (W, H) model input has h x w = ceil(H / s) x ceil(W / s)
cells (the ResNet's padded stride-2 layers round up); cell (i, j) is centred at normalised image
coordinates ((j + 0.5) / w, (i + 0.5) / h), as the encoder cells (`model.geometry.cell_centres`).
Every cell takes the on-disk pixel nearest to its centre (nearest sampling: class labels are never
blurred, and depth is never interpolated across an object's edge), so no image is resized here.

Per cell:
- `dense_labels (h, w) uint8`: class index (obj_id - 1) of the object whose visible mask holds the
  pixel, background = `catalog.num_classes` elsewhere (also on the gripper, which is no target).
  Every object of the frame is labelled whatever its `visib_fract`: a pixel of a mostly hidden
  object still shows that object.
- `dense_coords (h, w, 3) float16`: the object-frame point seen at the pixel, R^T (X - t) with X
  the pixel back-projected with its depth and the on-disk K, divided by the object's half-extent
  (`size_m / 2`, its centred model box) so it lies in [-1, 1]; 0 where not valid.
- `dense_coord_mask (h, w) bool`: where `dense_coords` is valid: an object's pixel with depth > 0
  (the reader's convention: 0 = no measurement) whose point lies inside the object's box enlarged
  by `BOX_TOLERANCE` (a point outside it is depth from behind the object's edge, not the object).
  Points inside that margin are clipped to [-1, 1].
"""

from __future__ import annotations

import math

import numpy as np
import torch

from motpose_core.catalog import ObjectCatalog
from motpose_core.data.reader import DataError, load_depth, load_mask
from motpose_core.data.types import Frame

BOX_TOLERANCE = 0.1  # fraction of the half-extent a valid point may lie outside the object's box


def dense_grid_size(image_size: tuple[int, int], stride: int) -> tuple[int, int]:
    """(w, h) cells of a stride-`stride` feature map over a (W, H) model input."""
    return math.ceil(image_size[0] / stride), math.ceil(image_size[1] / stride)


def cell_pixels(frame: Frame, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A (w, h) grid over the frame -> the on-disk pixel columns (w,) and rows (h,) nearest to the cell
    centres: the pixels whose depth and masks give the cells' targets."""
    w, h = grid
    w0, h0 = frame.image_size
    us = np.clip(np.rint((np.arange(w) + 0.5) / w * w0 - 0.5), 0, w0 - 1).astype(np.int64)
    vs = np.clip(np.rint((np.arange(h) + 0.5) / h * h0 - 0.5), 0, h0 - 1).astype(np.int64)
    return us, vs


def _checked(image: np.ndarray, frame: Frame, path: object, what: str) -> np.ndarray:
    w0, h0 = frame.image_size
    if image.shape != (h0, w0):
        raise DataError(f"{path}: {what} is {image.shape[1]}x{image.shape[0]} but the frame's image "
                        f"is {w0}x{h0}")
    return image


def dense_frame_targets(frame: Frame, image_size: tuple[int, int], stride: int,
                        catalog: ObjectCatalog) -> dict[str, torch.Tensor]:
    """The dense targets (module docstring) of one frame for a (W, H) model input and a feature
    map of stride `stride`. Needs the frame's depth and every object's mask_visib on disk."""
    if stride < 1:
        raise ValueError(f"dense target stride must be >= 1, got {stride}")
    if catalog.num_classes > 254:
        raise ValueError(f"dense targets hold class indices as uint8: at most 254 classes, "
                         f"got {catalog.num_classes}")
    us, vs = cell_pixels(frame, dense_grid_size(image_size, stride))
    depth = _checked(load_depth(frame), frame, frame.depth_path, "depth")[np.ix_(vs, us)]  # (h, w) metres
    K = np.asarray(frame.K, dtype=np.float64)
    u, v = np.meshgrid(us.astype(np.float64), vs.astype(np.float64))  # (h, w) each
    z = depth.astype(np.float64)
    camera = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=-1)  # (h, w, 3)
    labels = np.full(depth.shape, catalog.num_classes, dtype=np.uint8)  # (h, w)
    coords = np.zeros((*depth.shape, 3), dtype=np.float32)  # (h, w, 3)
    valid = np.zeros(depth.shape, dtype=bool)  # (h, w)
    sequence = frame.image_path.parent.parent
    for obj in frame.objects:
        if obj.mask_path is None:
            name = "?" if obj.gt_index is None else f"{obj.gt_index:06d}"
            raise DataError(f"{sequence / 'mask_visib' / f'{frame.im_id:06d}_{name}.png'}: missing visible "
                            f"mask of object {obj.obj_id} in frame {frame.im_id} (the dense targets need it)")
        mask = _checked(load_mask(obj), frame, obj.mask_path, "mask")[np.ix_(vs, us)]  # (h, w) bool
        points = (camera[mask] - obj.t) @ obj.R / (catalog[obj.obj_id].size_m / 2.0)  # (n, 3) R^T (X - t)
        inside = (z[mask] > 0) & (np.abs(points) <= 1.0 + BOX_TOLERANCE).all(axis=1)  # (n,)
        labels[mask] = obj.obj_id - 1
        coords[mask] = np.where(inside[:, None], np.clip(points, -1.0, 1.0), 0.0)
        valid[mask] = inside
    return {"dense_labels": torch.from_numpy(labels),
            "dense_coords": torch.from_numpy(coords.astype(np.float16)),
            "dense_coord_mask": torch.from_numpy(valid)}
