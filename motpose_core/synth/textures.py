"""Per-class proxy textures: the class colour with a class-specific pattern, repeatable from the id.

Proxies of different classes can share a similar colour (two red boxes) but never the pattern, so
classes stay visually separable. The texture depends on the object id only, never on a seed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

TEXTURE_SIZE = 256
# pybullet maps a quarter of the texture (in u and v) onto each box face and the whole texture
# around a cylinder: patterns repeat 4x so that every face shows 2..5 periods.
FACE_FRACTION = 4
PATTERNS = ("stripes", "checker", "dots")


def class_texture(obj_id: int, color: tuple[int, int, int], size: int = TEXTURE_SIZE) -> np.ndarray:
    """(size, size, 3) uint8 RGB texture for object `obj_id` with base colour `color`."""
    base = np.asarray(color, dtype=np.float64)
    # The second colour: darker for light colours, lighter for dark ones, so the pattern always shows.
    second = base * 0.35 if base.mean() > 110 else base + (255.0 - base) * 0.6
    pattern = PATTERNS[(obj_id - 1) % len(PATTERNS)]
    periods = FACE_FRACTION * (2 + (obj_id - 1) // len(PATTERNS) % 4)  # 2..5 periods per box face
    angle = np.deg2rad((obj_id * 47) % 180)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64) / size
    u = xx * np.cos(angle) + yy * np.sin(angle)
    v = -xx * np.sin(angle) + yy * np.cos(angle)
    if pattern == "stripes":
        on = np.floor(u * periods * 2) % 2 == 0
    elif pattern == "checker":
        on = (np.floor(u * periods) + np.floor(v * periods)) % 2 == 0
    else:
        cu = (u * periods) % 1.0 - 0.5
        cv = (v * periods) % 1.0 - 0.5
        on = cu**2 + cv**2 < 0.09
    tex = np.where(on[..., None], second[None, None, :], base[None, None, :])
    return np.clip(np.rint(tex), 0, 255).astype(np.uint8)


def write_class_texture(obj_id: int, color: tuple[int, int, int], folder: Path) -> Path:
    """Write the texture of `obj_id` as a PNG under `folder` (for pybullet's loadTexture)."""
    path = Path(folder) / f"class_{obj_id:02d}.png"
    if not path.is_file():
        cv2.imwrite(str(path), cv2.cvtColor(class_texture(obj_id, color), cv2.COLOR_RGB2BGR))
    return path
