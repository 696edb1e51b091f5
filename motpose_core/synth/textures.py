"""Per-class proxy textures: the class colour with a class-specific pattern, repeatable from the id.

Proxies of different classes can share a similar colour (two red boxes) but never the pattern, so
classes stay visually separable. The texture depends on the object id only, never on a seed.

`class_texture` is the plain texture pybullet's own box and cylinder repeat on every face.
`proxy_atlas` is the texture of the marked proxy meshes (`proxy_mesh`): one cell per face, each with
the class pattern and a mark of black and white (black outside on light colours, white on dark ones):
- box: a square in one corner of every face (corners 0, 1, 2, 3, 0, 2 for faces +x, -x, +y, -y, +z,
  -z), which no half turn maps onto itself;
- cylinder: a band down the upper 60 % of the side at azimuth 0..30 degrees (its position shows the
  turn about the axis, its end which way up) and a dot off the centre of the top cap.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from motpose_core.synth.proxy_mesh import ATLAS_COLUMNS, ATLAS_ROWS

TEXTURE_SIZE = 256
# pybullet maps a quarter of the texture (in u and v) onto each box face and the whole texture
# around a cylinder: patterns repeat 4x so that every face shows 2..5 periods.
FACE_FRACTION = 4
PATTERNS = ("stripes", "checker", "dots")


def class_texture(obj_id: int, color: tuple[int, int, int], size: int = TEXTURE_SIZE,
                  face_fraction: int = FACE_FRACTION) -> np.ndarray:
    """(size, size, 3) uint8 RGB texture for object `obj_id` with base colour `color`; the pattern
    repeats `face_fraction` times (a face shows 1 / face_fraction of it)."""
    base = np.asarray(color, dtype=np.float64)
    # The second colour: darker for light colours, lighter for dark ones, so the pattern always shows.
    second = base * 0.35 if base.mean() > 110 else base + (255.0 - base) * 0.6
    pattern = PATTERNS[(obj_id - 1) % len(PATTERNS)]
    periods = face_fraction * (2 + (obj_id - 1) // len(PATTERNS) % 4)  # 2..5 periods per box face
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


ATLAS_CELL = 128
MARK_FRACTION = 0.3  # a box face's corner square: this fraction of the face's width and height
BOX_MARK_CORNERS = (0, 1, 2, 3, 0, 2)  # per face cell; corner k: (s, r) of CORNERS[k]
CORNERS = ((0, 0), (1, 0), (1, 1), (0, 1))  # (s right, r up) within a cell


def mark_tones(color: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The marks' outer and inner colours: black then white on light class colours, white then black
    on dark ones, so a mark stands out from both colours of the class pattern."""
    black, white = np.array([20.0, 20.0, 20.0]), np.array([235.0, 235.0, 235.0])
    return (black, white) if np.mean(color) > 110 else (white, black)


def _paint(region: np.ndarray, outer, inner, tones) -> None:
    """Paint a mark: the `outer` index (slices or a mask) in the outer tone, `inner` (a part of it) in
    the inner tone."""
    region[outer] = tones[0]
    region[inner] = tones[1]


def proxy_atlas(obj_id: int, color: tuple[int, int, int], kind: str) -> np.ndarray:
    """(2 * 128, 3 * 128, 3) uint8 RGB atlas of the marked proxy mesh of `kind` ("box" or "cylinder")."""
    n = ATLAS_CELL
    cell = class_texture(obj_id, color, n, face_fraction=1)
    atlas = np.tile(cell, (ATLAS_ROWS, ATLAS_COLUMNS, 1)).astype(np.float64)
    tones = mark_tones(color)
    if kind == "box":
        m, q = round(MARK_FRACTION * n), round(MARK_FRACTION * n / 4)
        for face, corner in enumerate(BOX_MARK_CORNERS):
            row, col = divmod(face, ATLAS_COLUMNS)
            s, r = CORNERS[corner]
            y0 = row * n + (0 if r else n - m)  # image rows run down, r up
            x0 = col * n + (n - m if s else 0)
            _paint(atlas, np.s_[y0:y0 + m, x0:x0 + m], np.s_[y0 + q:y0 + m - q, x0 + q:x0 + m - q], tones)
    elif kind == "cylinder":
        w, h = round(ATLAS_COLUMNS * n / 12), round(0.6 * n)  # side: azimuth 0..30 degrees, upper 60 %
        _paint(atlas, np.s_[:h, :w], np.s_[:h, w // 4:w - w // 4], tones)
        yy, xx = np.mgrid[0:n, 0:n]
        d2 = (xx - 0.75 * n) ** 2 + (yy - 0.5 * n) ** 2  # top cap (cell 3): a dot toward +x
        _paint(atlas[n:2 * n, 0:n], d2 < (0.15 * n) ** 2, d2 < (0.07 * n) ** 2, tones)
    else:
        raise ValueError(f"proxy shape must be box or cylinder, got {kind!r}")
    return np.clip(np.rint(atlas), 0, 255).astype(np.uint8)


def write_proxy_atlas(obj_id: int, color: tuple[int, int, int], kind: str, folder: Path) -> Path:
    """Write the atlas of `obj_id`'s marked proxy as a PNG under `folder` (once)."""
    path = Path(folder) / f"atlas_{kind}_{obj_id:02d}.png"
    if not path.is_file():
        cv2.imwrite(str(path), cv2.cvtColor(proxy_atlas(obj_id, color, kind), cv2.COLOR_RGB2BGR))
    return path
