"""A BOP mesh's own look for pybullet: its texture map, or its vertex colours baked into a texture.

BOP models are PLY files in millimetres. Textured ones (YCB-V's `models/`) name their image in a
`comment TextureFile NAME` header line (resolved beside the PLY) and carry per-vertex texture
coordinates (`texture_u`, `texture_v`); others (LM, T-LESS) carry per-vertex (or per-face)
`red green blue`.
pybullet reads OBJ and applies one texture per body (`Renderer` loads `MeshVisual.texture`), and
its TinyRenderer samples textures at the nearest texel, so (written once per cache folder):
- a textured mesh becomes an OBJ with the PLY's texture coordinates, its image copied as PNG;
- a coloured one becomes an OBJ whose triangles each own three vertices with one texture
  coordinate, the centre of the texel of the triangle's mean colour in a fixed 32-level RGB cube
  (256 x 128 texels): each triangle is drawn flat in its colour, within 4 levels per channel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from motpose_core.catalog import CatalogError

CUBE_LEVELS = 32  # colour levels per channel of the vertex-colour texture
CUBE_WIDTH = 256  # texels per row of that texture: 32 ** 3 colours in 256 x 128


@dataclass(frozen=True)
class MeshVisual:
    """An OBJ (millimetres, with texture coordinates) and the texture image its coordinates index."""

    obj: Path
    texture: Path


def _ply_header(ply: Path) -> list[str]:
    """The header lines of a PLY file (up to `end_header`)."""
    header = []
    with Path(ply).open("rb") as f:
        for raw in f:
            line = raw.decode("latin-1").strip()
            if line == "end_header" or len(header) > 1000:
                break
            header.append(line)
    return header


def _texture_name(header: list[str]) -> str | None:
    names = [line.split(None, 2)[2].strip() for line in header
             if line.lower().startswith("comment texturefile") and len(line.split(None, 2)) == 3]
    return names[0] if names else None


def ply_texture_file(ply: Path) -> Path | None:
    """The texture image a PLY header names (`comment TextureFile NAME`), beside the PLY; None when
    it names none. Raises CatalogError naming the image when it is missing."""
    name = _texture_name(_ply_header(ply))
    if name is None:
        return None
    image = Path(ply).parent / name
    if not image.is_file():
        raise CatalogError(f"{ply}: its texture file {image} is missing (named by 'comment TextureFile')")
    return image


def check_mesh_visuals(mesh_paths: list[Path]) -> None:
    """Fail early (CatalogError naming the file) when a PLY names a texture image that is missing."""
    for path in mesh_paths:
        if Path(path).suffix.lower() == ".ply":
            ply_texture_file(path)


def _obj_text(vertices: np.ndarray, uv: np.ndarray, normals: np.ndarray, faces: np.ndarray) -> str:
    """OBJ text: vertex i has texture coordinate i and normal i; faces (F, 3) are 0-based."""
    lines = [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    lines += [f"vn {x:.5f} {y:.5f} {z:.5f}" for x, y, z in normals]
    lines += ["f " + " ".join(f"{i}/{i}/{i}" for i in tri) for tri in faces + 1]
    return "\n".join(lines) + "\n"


def colour_cube_texture() -> np.ndarray:
    """(128, 256, 3) uint8 RGB: texel k holds colour (r, g, b) levels k // 1024, k // 32 % 32, k % 32."""
    k = np.arange(CUBE_LEVELS**3)
    levels = np.stack([k // CUBE_LEVELS**2, k // CUBE_LEVELS % CUBE_LEVELS, k % CUBE_LEVELS], axis=1)
    step = 256 // CUBE_LEVELS
    return (levels * step + step // 2).astype(np.uint8).reshape(-1, CUBE_WIDTH, 3)


def _cube_uv(colours: np.ndarray) -> np.ndarray:
    """(N, 2) OBJ texture coordinates (v up) of the texel centres of (N, 3) uint8 colours."""
    q = colours.astype(np.int64) * CUBE_LEVELS // 256
    k = (q[:, 0] * CUBE_LEVELS + q[:, 1]) * CUBE_LEVELS + q[:, 2]
    rows = CUBE_LEVELS**3 // CUBE_WIDTH
    return np.stack([(k % CUBE_WIDTH + 0.5) / CUBE_WIDTH, 1.0 - (k // CUBE_WIDTH + 0.5) / rows], axis=1)


def mesh_visual(mesh_path: Path, cache_dir: Path) -> MeshVisual | None:
    """The look of a BOP PLY mesh written into `cache_dir` (once): its texture map or its vertex (or
    face) colours; None when it has neither (it is then drawn in its class texture)."""
    mesh_path, cache_dir = Path(mesh_path), Path(cache_dir)
    if mesh_path.suffix.lower() != ".ply":
        return None
    header = _ply_header(mesh_path)
    image = ply_texture_file(mesh_path)
    if image is None and not any(line.split()[:1] == ["property"] and line.split()[-1] == "red"
                                 for line in header):
        return None
    obj = cache_dir / f"{mesh_path.stem}_visual.obj"
    texture = cache_dir / (f"{mesh_path.stem}_texture.png" if image is not None else "colour_cube.png")
    if not obj.is_file():
        _write_visual(mesh_path, image, obj, texture)
    return MeshVisual(obj, texture)


def _write_visual(mesh_path: Path, image: Path | None, obj: Path, texture: Path) -> None:
    """Write the OBJ and its texture: the PLY's image and texture coordinates, or its colours baked
    into the colour cube."""
    import trimesh

    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    normals = np.asarray(mesh.vertex_normals)
    if image is not None:
        uv = getattr(mesh.visual, "uv", None)
        if uv is None or len(uv) != len(vertices):
            raise CatalogError(f"{mesh_path}: names texture {image.name} but has no per-vertex texture "
                               "coordinates (texture_u, texture_v)")
        rgb = cv2.imread(str(image), cv2.IMREAD_COLOR)
        if rgb is None:
            raise CatalogError(f"{mesh_path}: its texture file {image} is not a readable image")
        cv2.imwrite(str(texture), rgb)
        obj.write_text(_obj_text(vertices, np.asarray(uv), normals, faces))
        return
    if getattr(mesh.visual, "kind", None) == "face":
        face_colours = np.asarray(mesh.visual.face_colors)[:, :3].astype(np.uint8)
    else:
        colours = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.float64)
        face_colours = np.rint(colours[faces].mean(axis=1)).astype(np.uint8)  # (F, 3)
    corners = faces.reshape(-1)  # every triangle its own three vertices, one colour
    uv = np.repeat(_cube_uv(face_colours), 3, axis=0)
    obj.write_text(_obj_text(vertices[corners], uv, normals[corners], np.arange(len(corners)).reshape(-1, 3)))
    if not texture.is_file():
        cv2.imwrite(str(texture), cv2.cvtColor(colour_cube_texture(), cv2.COLOR_RGB2BGR))
