"""Proxy box and cylinder meshes (OBJ with texture coordinates) whose atlas texture marks every face.

pybullet's own box and cylinder map the same texture onto every face, so a proxy looks the same after
a half turn about any of its axes (a cylinder after any turn about its own): its rotation cannot be
seen in the image. These meshes map each face to its own cell of a 3 x 2 texture atlas
(`textures.proxy_atlas`), whose marks make the pose unambiguous.

Geometry as pybullet's primitives: centred on the origin, the cylinder along z, in millimetres (the
mesh kind's scale). Atlas cells, row-major from the image's top left: box faces +x, -x, +y, -y, +z,
-z in cells 0..5; the cylinder's side spans the top row (cells 0..2, starting at azimuth 0 = +x),
its top cap is cell 3, its bottom cap cell 4. Each face's (u, v) axes follow the right-hand rule
with its outward normal, so triangles wind counter-clockwise seen from outside.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ATLAS_COLUMNS, ATLAS_ROWS = 3, 2
CYLINDER_SEGMENTS = 32
# Box faces: (outward normal, u axis, v axis), u x v = normal.
BOX_FACES = (
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
    ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    ((0, 0, -1), (-1, 0, 0), (0, 1, 0)),
)


def cell_uv(cell: int, s: float, r: float) -> tuple[float, float]:
    """OBJ texture coordinates (v up from the image bottom) of the point (s, r) in [0, 1]^2 of an atlas
    cell, s to the right and r up within the cell."""
    row, col = divmod(cell, ATLAS_COLUMNS)
    return (col + s) / ATLAS_COLUMNS, 1.0 - (row + 1.0 - r) / ATLAS_ROWS


class _Obj:
    """OBJ text under construction: vertices with their own texture coordinate and normal."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.count = 0

    def vertex(self, xyz, uv, normal) -> int:
        self.lines += ["v {:.4f} {:.4f} {:.4f}".format(*xyz), "vt {:.6f} {:.6f}".format(*uv),
                       "vn {:.6f} {:.6f} {:.6f}".format(*normal)]
        self.count += 1
        return self.count

    def triangle(self, a: int, b: int, c: int) -> None:
        self.lines.append("f " + " ".join(f"{i}/{i}/{i}" for i in (a, b, c)))

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def box_obj(extents_mm: np.ndarray) -> str:
    """OBJ text of a box with the given extents (3,), each face on its atlas cell."""
    half = np.asarray(extents_mm, dtype=np.float64) / 2.0
    obj = _Obj()
    for cell, (n, u, v) in enumerate(BOX_FACES):
        n, u, v = (np.asarray(a, dtype=np.float64) for a in (n, u, v))
        corners = [obj.vertex(half * (n + su * u + sv * v), cell_uv(cell, (su + 1) / 2, (sv + 1) / 2), n)
                   for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        obj.triangle(corners[0], corners[1], corners[2])
        obj.triangle(corners[0], corners[2], corners[3])
    return obj.text()


def cylinder_obj(radius_mm: float, length_mm: float, segments: int = CYLINDER_SEGMENTS) -> str:
    """OBJ text of a cylinder along z: side on the atlas's top row, caps on cells 3 (top) and 4."""
    obj = _Obj()
    half = length_mm / 2.0
    angles = np.linspace(0.0, 2.0 * np.pi, segments + 1)  # the seam's vertices twice (u = 0 and 1)
    for k in range(segments):
        quad = []
        for a, s in ((angles[k], k / segments), (angles[k + 1], (k + 1) / segments)):
            normal = (np.cos(a), np.sin(a), 0.0)
            xy = (radius_mm * normal[0], radius_mm * normal[1])
            quad.append([obj.vertex((*xy, z), (s, cell_uv(0, 0.0, r)[1]), normal)
                         for z, r in ((-half, 0.0), (half, 1.0))])
        (b0, t0), (b1, t1) = quad
        obj.triangle(b0, b1, t1)
        obj.triangle(b0, t1, t0)
    for cell, z, sign in ((3, half, 1.0), (4, -half, -1.0)):
        centre = obj.vertex((0.0, 0.0, z), cell_uv(cell, 0.5, 0.5), (0.0, 0.0, sign))
        # The cap seen from outside: (u, v) = (x, y) on the top, (-x, y) on the bottom.
        rim = [obj.vertex((radius_mm * np.cos(a), radius_mm * np.sin(a), z),
                          cell_uv(cell, 0.5 + 0.5 * sign * np.cos(a), 0.5 + 0.5 * np.sin(a)),
                          (0.0, 0.0, sign))
               for a in angles[:-1]]
        for k in range(segments):
            a, b = rim[k], rim[(k + 1) % segments]
            if sign > 0:
                obj.triangle(centre, a, b)
            else:
                obj.triangle(centre, b, a)
    return obj.text()


def write_proxy_obj(kind: str, extents_m: np.ndarray, path: Path) -> Path:
    """Write the proxy mesh of `kind` ("box" or "cylinder", pybullet's sizes) to `path` once."""
    path = Path(path)
    if not path.is_file():
        extents_mm = np.asarray(extents_m, dtype=np.float64) * 1000.0
        if kind == "box":
            text = box_obj(extents_mm)
        elif kind == "cylinder":
            text = cylinder_obj((extents_mm[0] + extents_mm[1]) / 4.0, float(extents_mm[2]))
        else:
            raise ValueError(f"proxy shape must be box or cylinder, got {kind!r}")
        path.write_text(text)
    return path
