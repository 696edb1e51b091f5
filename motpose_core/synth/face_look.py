"""The "faces" proxy look: every face of a proxy tells itself apart, the class stays readable.

On the marked look every face shows the same class pattern and only a small corner square differs in
position, so nothing local says which face is which. Here each face (a box's six faces; a cylinder's
two caps and four 90-degree side sectors) carries its own large glyph (a letter or digit) in its own accent
colour, over the class texture (`textures.class_texture`), which stays untinted:
- glyphs L, P, K, 4, 7, 3 (one per face cell, centred): of the letters and digits of OpenCV's
  Hershey font, the six that overlap themselves and each other least after any quarter or half turn
  (at most 47 % of their union), so no turn of a box maps a face's appearance onto itself or another;
- the glyph's stroke is filled with a per-face accent colour (visible at low resolution, where the
  letter's shape blurs) and outlined in the marks' tone (black on light class colours, white on dark);
- glyphs cover at most 15 % of a face: everything else is the class colour and pattern, so
  the class can be read from every face;
- each glyph keeps its shape on the object: it is drawn into the atlas cell pre-stretched by the
  face's aspect ratio, its box a fixed fraction of the face, stretched by at most 1.6 on long faces.
The "tinted" look is the same with each face's class texture also blended toward its own tint
(`FACE_TINTS`, weight `TINT`): a cue that survives low resolution, where a glyph is a few pixels,
at some cost to the class colour (the class pattern stays).
The atlas depends on the object id, colour, shape, size and tint only, never on a seed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from motpose_core.synth.proxy_mesh import ATLAS_COLUMNS, ATLAS_ROWS, BOX_FACES
from motpose_core.synth.textures import ATLAS_CELL, class_texture, mark_tones

GLYPHS = "LPK473"  # one per face cell, in atlas order
ACCENTS = ((0, 200, 255), (255, 40, 220), (255, 225, 0), (60, 230, 60), (255, 120, 0), (120, 80, 255))
GLYPH_FRACTION = 0.7  # the glyph's box: this fraction of the face's width and height ...
GLYPH_ASPECT = 1.6  # ... stretched at most this much (a glyph on a long face grows with it, in bounds)
FACE_TINTS = ((230, 40, 40), (40, 200, 60), (40, 90, 240), (240, 220, 40), (220, 60, 220), (40, 220, 230))
TINT = 0.4  # the tinted look: each face's class texture this far toward its FACE_TINTS colour
CYLINDER_SECTORS = 4  # side sectors of 90 degrees, from azimuth 0 (+x) counter-clockwise
_CANVAS = 96  # glyph masks are drawn on a square canvas of this size, then stretched to the face


def glyph_masks(letter: str) -> tuple[np.ndarray, np.ndarray]:
    """(outline, stroke) bool masks (96, 96) of a glyph: the letter's stroke grown by its outline, and
    the stroke, upright (the letter's top toward row 0)."""
    stroke = np.zeros((_CANVAS, _CANVAS), dtype=np.uint8)
    font, thickness = cv2.FONT_HERSHEY_SIMPLEX, 14
    (w, h), _ = cv2.getTextSize(letter, font, 1.0, thickness)
    scale = 0.8 * _CANVAS / max(w, h)
    (w, h), _ = cv2.getTextSize(letter, font, scale, thickness)
    origin = ((_CANVAS - w) // 2, (_CANVAS + h) // 2)
    cv2.putText(stroke, letter, origin, font, scale, 1, thickness, cv2.LINE_8)
    x, y, w, h = cv2.boundingRect(stroke)  # centre the letter's box: its shape alone is asymmetric
    stroke = np.roll(stroke, ((_CANVAS - h) // 2 - y, (_CANVAS - w) // 2 - x), axis=(0, 1))
    outline = cv2.dilate(stroke, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    return outline > 0, stroke > 0


def _face_sizes(kind: str, extents_mm: np.ndarray) -> list[tuple[float, float]]:
    """(width along the cell's s, height along its r) in mm of each face cell of the proxy mesh."""
    e = np.asarray(extents_mm, dtype=np.float64)
    if kind == "box":
        return [(float(np.abs(u) @ e), float(np.abs(v) @ e)) for _, u, v in BOX_FACES]
    if kind == "cylinder":
        radius, length = (e[0] + e[1]) / 4.0, float(e[2])
        sector = (2.0 * np.pi * radius / CYLINDER_SECTORS, length)
        return [sector] * CYLINDER_SECTORS + [(2.0 * radius, 2.0 * radius)] * 2
    raise ValueError(f"proxy shape must be box or cylinder, got {kind!r}")


def _face_windows(kind: str) -> list[tuple[int, int, int, int]]:
    """Pixel window (x0, y0, width, height) of each face in the atlas, in glyph order."""
    n = ATLAS_CELL
    if kind == "box":
        return [(col * n, row * n, n, n) for row, col in (divmod(f, ATLAS_COLUMNS) for f in range(6))]
    side = ATLAS_COLUMNS * n // CYLINDER_SECTORS  # the side spans the top row, azimuth 0 at its left
    return [(k * side, 0, side, n) for k in range(CYLINDER_SECTORS)] + [(0, n, n, n), (n, n, n, n)]


def _paint_glyph(atlas: np.ndarray, window: tuple[int, int, int, int], size_mm: tuple[float, float],
                 index: int, tone: np.ndarray) -> None:
    """Paint glyph `index` centred in the atlas window of a face of `size_mm` (width, height)."""
    x0, y0, w, h = window
    width, height = (GLYPH_FRACTION * s for s in size_mm)
    width, height = min(width, GLYPH_ASPECT * height), min(height, GLYPH_ASPECT * width)
    gw, gh = max(3, round(width / size_mm[0] * w)), max(3, round(height / size_mm[1] * h))
    gx, gy = x0 + (w - gw) // 2, y0 + (h - gh) // 2
    region = atlas[gy:gy + gh, gx:gx + gw]
    for mask, colour in zip(glyph_masks(GLYPHS[index]), (tone, np.asarray(ACCENTS[index], dtype=np.float64)),
                            strict=True):
        stretched = cv2.resize(mask.astype(np.float32), (gw, gh), interpolation=cv2.INTER_AREA) >= 0.5
        region[stretched] = colour


def faces_atlas(obj_id: int, color: tuple[int, int, int], kind: str, extents_mm,
                tint: float = 0.0) -> np.ndarray:
    """(2 * 128, 3 * 128, 3) uint8 RGB atlas of the faces look for the proxy mesh of `kind` ("box" or
    "cylinder") with the model box `extents_mm` (3,); `tint` > 0: each face's texture blended that far
    toward its `FACE_TINTS` colour (the tinted look)."""
    if not 0.0 <= tint < 1.0:
        raise ValueError(f"tint must be in [0, 1), got {tint}")
    sizes = _face_sizes(kind, extents_mm)
    n = ATLAS_CELL
    atlas = np.tile(class_texture(obj_id, color, n, face_fraction=1),
                    (ATLAS_ROWS, ATLAS_COLUMNS, 1)).astype(np.float64)
    tone = mark_tones(color)[0]
    for index, face in enumerate(face_cells(atlas, kind)):  # views into the atlas
        face += tint * (np.asarray(FACE_TINTS[index], dtype=np.float64) - face)
    for index, (window, size) in enumerate(zip(_face_windows(kind), sizes, strict=True)):
        _paint_glyph(atlas, window, size, index, tone)
    return np.clip(np.rint(atlas), 0, 255).astype(np.uint8)


def face_cells(atlas: np.ndarray, kind: str) -> list[np.ndarray]:
    """The pixels of each face in an atlas of the proxy mesh of `kind` (box faces +x..-z; cylinder
    side sectors from azimuth 0, then the top and bottom caps), in glyph order."""
    return [atlas[y0:y0 + h, x0:x0 + w] for x0, y0, w, h in _face_windows(kind)]


def write_faces_atlas(obj_id: int, color: tuple[int, int, int], kind: str, extents_mm,
                      folder: Path, tint: float = 0.0) -> Path:
    """Write the faces-look atlas of `obj_id` (tinted by `tint`) as a PNG under `folder` (once; the
    folder is per catalogue, so the id fixes the size)."""
    path = Path(folder) / f"faces_{kind}_{obj_id:02d}_tint{round(100 * tint):02d}.png"
    if not path.is_file():
        atlas = faces_atlas(obj_id, color, kind, extents_mm, tint)
        cv2.imwrite(str(path), cv2.cvtColor(atlas, cv2.COLOR_RGB2BGR))
    return path
