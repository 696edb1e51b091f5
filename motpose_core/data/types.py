"""Plain data types shared by the reader, the generator, training, evaluation and the node.

Units: metres for translations, pixels for boxes (x, y, w, h as BOP writes them), object ids are
BOP ids (1-based); class indices inside the model are `obj_id - 1`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class ObjectAnnotation:
    """Ground truth of one object instance in one frame."""

    obj_id: int
    R: np.ndarray  # (3, 3) model -> camera rotation
    t: np.ndarray  # (3,) model -> camera translation, metres
    bbox_obj: np.ndarray  # (4,) x, y, w, h in pixels of the whole (projected) object
    bbox_visib: np.ndarray  # (4,) x, y, w, h in pixels of the visible part
    visib_fract: float
    px_count_visib: int = 0
    mask_path: Path | None = None
    gt_index: int | None = None  # position in the frame's scene_gt list (names its mask_visib file)


@dataclass
class Frame:
    """One image of a sequence with its camera and ground truth (targets only: no gripper)."""

    scene_id: int
    im_id: int
    image_path: Path
    K: np.ndarray  # (3, 3) for the image at `image_size`
    image_size: tuple[int, int]  # (width, height) the K refers to
    depth_scale: float = 1.0
    depth_path: Path | None = None
    objects: list[ObjectAnnotation] = field(default_factory=list)


@dataclass
class Sequence:
    """A video: consecutive frames of one scene (one SynPick simulation / one BOP scene)."""

    path: Path
    split: str
    scene_id: int
    frames: list[Frame]
    fps: float = 15.0
