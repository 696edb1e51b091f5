"""Training windows: T consecutive frames of one sequence, with the targets the model's losses need.

Normalised image coordinates run from 0 at the image's left/top edge to 1 at its right/bottom edge,
so they do not depend on the resolution: a pixel coordinate u (OpenCV, pixel centres at integers)
becomes (u + 0.5) / W (`normalise_points` / `denormalise_points`). Boxes are BOP's visible boxes
(x, y, w, h over whole pixels) as normalised cx, cy, w, h.

`RandomLengthCollate` (training option `data.random_window_length`) cuts each batch's windows to
one random length 1..T (consecutive frames, the last supervised), so a fused model also learns the
outputs it gives with fewer past frames.
"""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Sequence as SequenceOf
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from motpose_core.catalog import ObjectCatalog, load_catalog
from motpose_core.data.dense_targets import dense_frame_targets
from motpose_core.data.reader import find_sequences, frame_K, load_image, read_sequence
from motpose_core.data.types import Frame, Sequence
from motpose_core.geometry import NUM_KEYPOINTS, ibb_keypoints, project_model

PAPER_MIN_VISIB = 0.3  # the paper trains and evaluates on objects at least 30 % visible


def normalise_points(uv: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(n, 2) OpenCV pixel coordinates to normalised [0, 1] image coordinates for size (W, H)."""
    return (np.asarray(uv, dtype=np.float64) + 0.5) / np.asarray(size, dtype=np.float64)


def denormalise_points(xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Inverse of `normalise_points`."""
    return np.asarray(xy, dtype=np.float64) * np.asarray(size, dtype=np.float64) - 0.5


def frame_targets(frame: Frame, image_size: tuple[int, int], catalog: ObjectCatalog,
                  min_visib: float = PAPER_MIN_VISIB) -> dict:
    """The target dict of one frame for its image resized to `image_size` = (W, H).

    Objects under `min_visib` or without visible pixels are left out.
    """
    W, H = image_size
    w0, h0 = frame.image_size
    K = frame_K(frame, image_size)
    objs = [o for o in frame.objects
            if o.visib_fract >= min_visib and o.bbox_visib[2] > 0 and o.bbox_visib[3] > 0]
    boxes = np.zeros((len(objs), 4))  # (M, 4) cx, cy, w, h normalised
    keypoints = np.zeros((len(objs), NUM_KEYPOINTS, 2))  # (M, 32, 2) normalised
    for i, o in enumerate(objs):
        x, y, bw, bh = o.bbox_visib
        boxes[i] = [(x + bw / 2.0) / w0, (y + bh / 2.0) / h0, bw / w0, bh / h0]
        uv = project_model(ibb_keypoints(catalog[o.obj_id].size_m), o.R, o.t, K)
        keypoints[i] = normalise_points(uv, (W, H))
    return {
        "labels": torch.tensor([o.obj_id - 1 for o in objs], dtype=torch.int64),
        "boxes": torch.from_numpy(np.clip(boxes, 0.0, 1.0)).float(),
        "keypoints": torch.from_numpy(keypoints).float(),
        "R": torch.from_numpy(np.stack([o.R for o in objs]) if objs else np.zeros((0, 3, 3))).float(),
        "t": torch.from_numpy(np.stack([o.t for o in objs]) if objs else np.zeros((0, 3))).float(),
        "K": torch.from_numpy(K).float(),
        "obj_ids": torch.tensor([o.obj_id for o in objs], dtype=torch.int64),
        "scene_id": int(frame.scene_id),
        "im_id": int(frame.im_id),
    }


def _image_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0


def _jitter(images: torch.Tensor) -> torch.Tensor:
    """Photometric augmentation, the same for every frame of a window: brightness, contrast,
    saturation (geometry untouched, so the targets stay exact). images: (T, 3, H, W) in [0, 1]."""
    b, c, s = (1.0 + (torch.rand(3) - 0.5) * 0.4).tolist()
    gray = images.mean(dim=1, keepdim=True)  # (T, 1, H, W)
    out = gray + (images - gray) * s
    out = out.mean(dim=(1, 2, 3), keepdim=True) + (out - out.mean(dim=(1, 2, 3), keepdim=True)) * c
    return (out * b).clamp(0.0, 1.0)


class WindowDataset(Dataset):
    """Windows of `window` consecutive frames of one sequence (never across sequences).

    Window starts are `stride` frames apart within each sequence. Item: (images (T, 3, H, W) float
    RGB in [0, 1], list of T target dicts as `frame_targets`). With `dense_stride` > 0 each target
    dict also holds the per-pixel targets of a feature map of that stride (`dense_frame_targets`:
    dense_labels, dense_coords, dense_coord_mask), read from the frame's depth and mask_visib.
    """

    def __init__(self, sequences: SequenceOf[Sequence | str | Path], window: int = 2, stride: int = 1,
                 image_size: tuple[int, int] = (640, 480), catalog: ObjectCatalog | None = None,
                 min_visib: float = PAPER_MIN_VISIB, augment: bool = False, dense_stride: int = 0) -> None:
        if window < 1 or stride < 1:
            raise ValueError(f"window and stride must be >= 1, got window={window}, stride={stride}")
        if len(image_size) != 2 or min(image_size) < 1:
            raise ValueError(f"image_size must be (W, H) with positive sizes, got {image_size}")
        self.catalog = catalog or load_catalog()
        self.sequences = []
        for s in sequences:
            if isinstance(s, Sequence):
                self.sequences.append(s)
            else:
                self.sequences += [read_sequence(p, catalog=self.catalog) for p in find_sequences(s)]
        self.window, self.stride = int(window), int(stride)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.min_visib, self.augment = float(min_visib), bool(augment)
        if isinstance(dense_stride, bool) or not isinstance(dense_stride, int) or dense_stride < 0:
            raise ValueError(f"dense_stride must be 0 (no dense targets) or a positive stride, "
                             f"got {dense_stride!r}")
        self.dense_stride = dense_stride
        self.index = [(si, start) for si, seq in enumerate(self.sequences)
                      for start in range(0, len(seq.frames) - self.window + 1, self.stride)]
        if not self.index:
            raise ValueError(f"no sequence has {self.window} frames (got {len(self.sequences)} sequences)")

    def __len__(self) -> int:
        return len(self.index)

    def frames(self, i: int) -> list[Frame]:
        si, start = self.index[i]
        return self.sequences[si].frames[start:start + self.window]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, list[dict]]:
        frames = self.frames(i)
        images = torch.stack([_image_tensor(load_image(f, self.image_size)) for f in frames])  # (T, 3, H, W)
        if self.augment:
            images = _jitter(images)
        targets = [frame_targets(f, self.image_size, self.catalog, self.min_visib) for f in frames]
        if self.dense_stride:
            for frame, target in zip(frames, targets, strict=True):
                target.update(dense_frame_targets(frame, self.image_size, self.dense_stride, self.catalog))
        return images, targets


def collate_windows(batch: list[tuple[torch.Tensor, list[dict]]]) -> tuple[torch.Tensor, list[list[dict]]]:
    """Stack windows: images (B, T, 3, H, W) and targets as B lists of T dicts."""
    return torch.stack([images for images, _ in batch]), [targets for _, targets in batch]


class RandomLengthCollate:
    """A collate function over windows cut to one random length per batch (`data.random_window_length`).

    Each batch draws L uniformly from 1..`window`; each item keeps L consecutive frames of its
    per-frame parts (images (T, ...) and the T target dicts) from a random start in 0..T-L, then
    `collate_fn` stacks them (torch's RNG, seeded per DataLoader worker). The supervised frame is
    the kept run's last, every frame of a window can be it, and the frames kept are consecutive, so
    the model's relative frame encoding sees their true offsets L-1..1. L = 1 trains the output a
    fused model gives at the first frame of a sequence or after a buffer reset (the streaming
    predictor's single-frame output). One length per batch keeps the batch a dense (B, L, ...)
    tensor, without padding or masks.
    """

    def __init__(self, collate_fn: Callable[[list], tuple], window: int) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be a positive integer, got {window!r}")
        self.collate_fn, self.window = collate_fn, window

    def __call__(self, batch: list[tuple]) -> tuple:
        length = int(torch.randint(1, self.window + 1, ()).item())
        starts = torch.randint(0, self.window - length + 1, (len(batch),)).tolist()
        return self.collate_fn([tuple(part[start:start + length] for part in item)
                                for start, item in zip(starts, batch, strict=True)])
