"""The generator's looks: the faces look (every face its own asymmetric glyph, the class still
readable on every face) and BOP meshes drawn with their own texture map or vertex colours."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motpose_core.catalog import CatalogError, load_catalog
from motpose_core.synth import GeneratorConfig, generate
from motpose_core.synth.face_look import FACE_TINTS, GLYPHS, TINT, face_cells, faces_atlas, glyph_masks
from motpose_core.synth.render import Camera, Renderer
from motpose_core.synth.scene import Tote, object_shape
from motpose_core.synth.textures import ATLAS_CELL, class_texture, proxy_atlas

CATALOG = load_catalog()


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _class_cells(obj_id: int, color, kind: str) -> list[np.ndarray]:
    """The faces of an atlas holding only the class texture (the faces look without its glyphs)."""
    return face_cells(np.tile(class_texture(obj_id, color, ATLAS_CELL, 1), (2, 3, 1)), kind)


def test_glyphs_are_asymmetric_and_unlike_each_other() -> None:
    """No quarter or half turn maps a glyph onto itself or another glyph (at most 50 % of their union
    overlap); the same measure finds the symmetric letters H, O, X, Z symmetric (over 85 %)."""
    strokes = {g: glyph_masks(g)[1] for g in GLYPHS}
    for g, mask in strokes.items():
        assert max(_iou(mask, np.rot90(mask, k)) for k in (1, 2, 3)) < 0.5, g
        for h, other in strokes.items():
            if h != g:
                assert max(_iou(mask, np.rot90(other, k)) for k in range(4)) < 0.5, (g, h)
    for g in "HOXZ":
        mask = glyph_masks(g)[1]
        assert _iou(mask, np.rot90(mask, 2)) > 0.85, g


@pytest.mark.parametrize("obj_id", [2, 18, 1])  # a box, the thinnest box, a cylinder
def test_every_face_distinct_even_in_its_centre(obj_id: int) -> None:
    """The middle of each face (40 % of its width and height) differs from every other face's middle
    under any turn (a box's faces, a cylinder's 4 side sectors and 2 caps); on the marked look all
    face middles are the same class pattern."""
    info = CATALOG[obj_id]
    kind = info.proxy_shape

    def middles(atlas: np.ndarray) -> list[np.ndarray]:
        out = []
        for cell in face_cells(atlas, kind):
            h, w = cell.shape[:2]
            middle = cell[round(0.3 * h):round(0.7 * h), round(0.3 * w):round(0.7 * w)]
            out.append(cv2.resize(middle, (48, 48), interpolation=cv2.INTER_AREA).astype(np.int32))
        return out

    faces = middles(faces_atlas(obj_id, info.proxy_color, kind, info.size_mm))
    assert len(faces) == 6
    for i, a in enumerate(faces):
        for j, b in enumerate(faces):
            for k in range(4):
                if (i, k) != (j, 0):
                    assert np.abs(a - np.rot90(b, k)).mean() > 12, (i, j, k)
    if kind == "box":
        marked = middles(proxy_atlas(obj_id, info.proxy_color, kind))
        assert all(np.array_equal(marked[0], m) for m in marked)


def test_class_readable_on_every_face() -> None:
    """Over all 21 classes: at least 84 % of every face is exactly its class texture, and every face is
    nearer (mean absolute difference) to its own class texture than to any other class's of the same
    shape, with a margin: the largest distance of a face to its own class is below half the smallest
    distance of any face to another class."""
    own, other = [], []
    cells = {o.obj_id: _class_cells(o.obj_id, o.proxy_color, o.proxy_shape) for o in CATALOG.objects}
    for o in CATALOG.objects:
        atlas = faces_atlas(o.obj_id, o.proxy_color, o.proxy_shape, o.size_mm)
        for f, face in enumerate(face_cells(atlas, o.proxy_shape)):
            face = face.astype(np.int32)
            assert (face == cells[o.obj_id][f]).all(-1).mean() >= 0.84, (o.obj_id, f)
            own.append(np.abs(face - cells[o.obj_id][f]).mean())
            other.append(min(np.abs(face - cells[k][f]).mean() for k in cells
                             if k != o.obj_id and CATALOG[k].proxy_shape == o.proxy_shape))
    assert max(own) < 0.5 * min(other)


def test_tinted_look_gives_each_face_its_colour_and_keeps_the_pattern() -> None:
    """The tinted look: outside its glyph each face is its class texture blended TINT toward its own
    tint (the pattern kept exactly), and the faces' mean colours differ (by over 25 in some channel)."""
    for o in CATALOG.objects:
        kind = o.proxy_shape
        faces = face_cells(faces_atlas(o.obj_id, o.proxy_color, kind, o.size_mm), kind)
        tinted = face_cells(faces_atlas(o.obj_id, o.proxy_color, kind, o.size_mm, TINT), kind)
        classes = _class_cells(o.obj_id, o.proxy_color, kind)
        for f, (face, tint_face, cls) in enumerate(zip(faces, tinted, classes, strict=True)):
            keep = (face == cls).all(-1)
            expected = np.rint(cls[keep] + TINT * (np.asarray(FACE_TINTS[f]) - cls[keep].astype(np.float64)))
            assert np.abs(tint_face[keep] - expected).max() <= 1, (o.obj_id, f)
        means = [face.reshape(-1, 3).mean(0) for face in tinted]
        assert min(np.abs(a - b).max() for i, a in enumerate(means) for b in means[i + 1:]) > 25, o.obj_id
    info = CATALOG[5]
    with pytest.raises(ValueError, match="tint"):
        faces_atlas(5, info.proxy_color, "box", info.size_mm, 1.0)


def test_faces_atlas_repeatable_and_per_class() -> None:
    info = CATALOG[5]
    atlas = faces_atlas(5, info.proxy_color, "box", info.size_mm)
    assert atlas.shape == (2 * ATLAS_CELL, 3 * ATLAS_CELL, 3) and atlas.dtype == np.uint8
    assert np.array_equal(atlas, faces_atlas(5, info.proxy_color, "box", info.size_mm))
    assert not np.array_equal(atlas, faces_atlas(3, CATALOG[3].proxy_color, "box", CATALOG[3].size_mm))
    with pytest.raises(ValueError, match="box or cylinder"):
        faces_atlas(5, info.proxy_color, "sphere", info.size_mm)


def _render(shape, R: np.ndarray, camera: Camera, tote: Tote, z: float) -> tuple[np.ndarray, np.ndarray]:
    """RGB (H, W, 3) int and the object's mask of a shape rendered alone at rotation R."""
    renderer = Renderer(camera, tote, np.array([0.0, 0.0, 1.0]))
    try:
        renderer.sync({1: (shape, np.array([0.0, 0.0, z]), Rotation.from_matrix(R).as_quat())})
        frame = renderer.render()
        return frame.rgb.astype(np.int32), frame.labels == 1
    finally:
        renderer.close()


def test_rendered_cube_faces_distinct_and_class_coloured(tmp_path: Path) -> None:
    """A cube in the faces look seen from above with each face up, each also after a half turn about
    the vertical: the 12 views differ pairwise inside the same silhouette, and at least 70 % of each
    view's pixels are those of the same mesh rendered with the class texture alone in every cell."""
    info = dataclasses.replace(CATALOG[2], size_mm=(100.0, 100.0, 100.0))
    faces = object_shape(info, tmp_path, "faces")
    class_only = tmp_path / "class_only.png"
    cells = np.tile(class_texture(2, info.proxy_color, ATLAS_CELL, 1), (2, 3, 1))
    cv2.imwrite(str(class_only), cv2.cvtColor(cells, cv2.COLOR_RGB2BGR))
    plain = dataclasses.replace(faces, texture=class_only)
    tote, z = Tote(), Tote().floor_z + 0.06
    camera = Camera.above_tote(96, 72, tote, 0.6, 30.0)
    ups = [Rotation.from_euler(axis, angle, degrees=True)  # faces +x, -x, +y, -y, +z, -z up
           for axis, angle in (("y", -90), ("y", 90), ("x", 90), ("x", -90), ("z", 0), ("x", 180))]
    views = []
    for up in ups:
        for turn in (0, 180):
            R = (Rotation.from_euler("z", turn, degrees=True) * up).as_matrix()
            rgb, mask = _render(faces, R, camera, tote, z)
            plain_rgb, plain_mask = _render(plain, R, camera, tote, z)
            assert np.array_equal(mask, plain_mask) and mask.sum() > 1000
            assert (np.abs(rgb - plain_rgb).max(-1)[mask] <= 8).mean() >= 0.7
            views.append((rgb, mask))
    for i, (a, mask) in enumerate(views):
        for b, other in views[:i]:
            assert np.array_equal(mask, other)
            assert np.abs(a - b)[mask].mean() > 10, i


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, columns: dict[str, np.ndarray],
               comments: tuple[str, ...] = ()) -> None:
    """An ASCII PLY with float vertex columns x, y, z plus `columns` (uchar for colours)."""
    props = ["x", "y", "z", *columns]
    types = {"red": "uchar", "green": "uchar", "blue": "uchar"}
    header = ["ply", "format ascii 1.0", *[f"comment {c}" for c in comments],
              f"element vertex {len(vertices)}",
              *[f"property {types.get(p, 'float')} {p}" for p in props],
              f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    data = np.column_stack([vertices, *columns.values()]) if columns else vertices
    rows = [" ".join(f"{v:g}" for v in row) for row in data] + [f"3 {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(header + rows) + "\n")


def _models(tmp_path: Path) -> Path:
    models = tmp_path / "models"
    models.mkdir()
    (models / "models_info.json").write_text(json.dumps(
        {"4": {"diameter": 142.0, "size_x": 100.0, "size_y": 100.0, "size_z": 20.0}}))
    return models


def _plate(models: Path, columns_of, comments: tuple[str, ...] = ()) -> None:
    """obj_000004.ply: a 100 x 100 x 20 mm plate of triangles up to 5 mm, each with its own three
    vertices; `columns_of(xyz)` gives the PLY's extra vertex columns."""
    import trimesh

    box = trimesh.creation.box(extents=(100.0, 100.0, 20.0))
    vertices, faces = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=5.0)
    tris = vertices[faces].reshape(-1, 3)
    faces = np.arange(len(tris)).reshape(-1, 3)
    _write_ply(models / "obj_000004.ply", tris, faces, columns_of(tris), comments)


QUADRANTS = {(0, 0): (220, 30, 30), (0, 1): (30, 190, 30), (1, 0): (40, 40, 230), (1, 1): (230, 210, 20)}


def _rendered_plate(models: Path, tmp_path: Path) -> tuple[np.ndarray, np.ndarray, Camera]:
    info = load_catalog(models_dir=models)[4]
    (tmp_path / "cache").mkdir()
    shape = object_shape(info, tmp_path / "cache")
    assert shape.kind == "mesh" and shape.visual_mesh is not None
    tote = Tote()
    camera = Camera.above_tote(160, 120, tote, 0.5, 30.0)
    rgb, mask = _render(shape, np.eye(3), camera, tote, tote.floor_z + 0.01)
    return rgb, mask, camera


def _chroma(rgb) -> np.ndarray:
    rgb = np.asarray(rgb, dtype=np.float64)
    return rgb / np.maximum(rgb.sum(-1, keepdims=True), 1.0)


def _nearest_colour(rgb: np.ndarray, palette: list) -> np.ndarray:
    """Index of the palette colour of the nearest chromaticity, per pixel (..., 3)."""
    d = np.linalg.norm(_chroma(rgb)[..., None, :] - _chroma(palette)[None], axis=-1)
    return d.argmin(-1)


def _quadrant_checks(rgb: np.ndarray, mask: np.ndarray, camera: Camera, expected) -> None:
    """Each quadrant of the plate's image (image left = model -x, image top = model +y) shows
    `expected[(row, col)]`, not the class colour, on at least 90 % of its inner pixels."""
    cx, cy = camera.K[0, 2], camera.K[1, 2]
    rows, cols = np.mgrid[0:camera.height, 0:camera.width]
    palette = [*expected.values(), CATALOG[4].proxy_color]
    nearest = _nearest_colour(rgb, palette)
    for index, (row, col) in enumerate(expected):
        inner = mask & (np.abs(cols - cx) > 5) & (np.abs(rows - cy) > 5)
        quadrant = inner & ((rows > cy) == bool(row)) & ((cols > cx) == bool(col))
        assert quadrant.sum() > 300
        assert (nearest[quadrant] == index).mean() > 0.9, (row, col)


def test_bop_mesh_rendered_with_its_texture_map(tmp_path: Path) -> None:
    """A PLY naming its texture (comment TextureFile, texture_u/v): the rendered plate shows the
    texture's four quadrants where its uv puts them, not the class colour."""
    models = _models(tmp_path)
    texture = np.zeros((64, 64, 3), dtype=np.uint8)
    for (row, col), colour in QUADRANTS.items():
        texture[row * 32:(row + 1) * 32, col * 32:(col + 1) * 32] = colour
    cv2.imwrite(str(models / "plate.png"), cv2.cvtColor(texture, cv2.COLOR_RGB2BGR))
    _plate(models, lambda xyz: {"texture_u": (xyz[:, 0] + 50) / 100, "texture_v": (xyz[:, 1] + 50) / 100},
           ("TextureFile plate.png",))
    rgb, mask, camera = _rendered_plate(models, tmp_path)
    _quadrant_checks(rgb, mask, camera, QUADRANTS)


def test_bop_mesh_rendered_with_its_vertex_colours(tmp_path: Path) -> None:
    """A PLY with per-vertex red, green, blue: each quadrant of the plate in its vertices' colour."""
    models = _models(tmp_path)

    def colours(xyz: np.ndarray) -> dict[str, np.ndarray]:
        key = zip((xyz[:, 1] < 0).astype(int), (xyz[:, 0] > 0).astype(int), strict=True)
        rgb = np.array([QUADRANTS[k] for k in key])
        return {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]}

    _plate(models, colours)
    rgb, mask, camera = _rendered_plate(models, tmp_path)
    _quadrant_checks(rgb, mask, camera, QUADRANTS)


def test_bop_texture_missing_is_named(tmp_path: Path) -> None:
    models = _models(tmp_path)
    _plate(models, lambda xyz: {"texture_u": xyz[:, 0] * 0, "texture_v": xyz[:, 1] * 0},
           ("TextureFile gone.png",))
    cfg = GeneratorConfig(resolution=(64, 48), frames=1, objects=1, models_dir=str(models))
    with pytest.raises(CatalogError, match=r"texture file .*gone\.png is missing"):
        generate(cfg, tmp_path / "out", ["test_move3"], sequences=1, progress=False)


def test_look_flag_rejects_unknown_values(capsys) -> None:
    from motpose_ros.cli import main

    with pytest.raises(SystemExit):
        main(["generate", "--out", "/nonexistent", "--look", "shiny"])
    assert "--look" in capsys.readouterr().err
