"""The SynPick-style generator: files, physical sanity, pose/mask consistency, determinism, actions,
and the marked proxies (closed outward-facing meshes whose marks move with every half turn). The
faces look and BOP meshes' own textures: `test_synth_looks.py`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from motpose_core.catalog import load_catalog
from motpose_core.geometry import box_corners, project_model
from motpose_core.synth import SPLITS, GeneratorConfig, generate, generate_sequence
from motpose_core.synth.config import DEPTH_SCALE, GeneratorConfigError, parse_resolution
from motpose_core.synth.generate import GRIPPER_KEY, _world_pose, sequence_complete
from motpose_core.synth.gripper import GRIPPER_SHAPE, Gripper
from motpose_core.synth.proxy_mesh import box_obj, cylinder_obj
from motpose_core.synth.render import Camera, Renderer
from motpose_core.synth.scene import (
    SETTLE_SPEED,
    SETTLE_SPIN,
    PhysicsScene,
    Tote,
    choose_objects,
    object_shape,
)
from motpose_core.synth.textures import class_texture, proxy_atlas

TINY = GeneratorConfig(resolution=(160, 120), frames=6, objects=4, seed=3)
CATALOG = load_catalog()


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate(TINY, out, ["train_pick3"], sequences=1, progress=False)
    return out / "train_pick3" / "000000"


def _mask(seq: Path, key: str, k: int) -> np.ndarray:
    return cv2.imread(str(seq / "mask_visib" / f"{int(key):06d}_{k:06d}.png"), cv2.IMREAD_GRAYSCALE)


def _world_positions(seq: Path, im_id: int) -> list[np.ndarray]:
    cam = _json(seq / "scene_camera.json")[str(im_id)]
    R_w2c = np.array(cam["cam_R_w2c"]).reshape(3, 3)
    t_w2c = np.array(cam["cam_t_w2c"]) / 1000.0
    entries = _json(seq / "scene_gt.json")[str(im_id)]
    return [R_w2c.T @ (np.array(e["cam_t_m2c"]) / 1000.0 - t_w2c) for e in entries]


def test_sequence_layout_and_formats(tiny: Path) -> None:
    gt, cam, info = (_json(tiny / f"{n}.json") for n in ("scene_gt", "scene_camera", "scene_gt_info"))
    assert list(gt) == [str(i) for i in range(TINY.frames)]  # unpadded decimal keys
    assert list(cam) == list(gt) == list(info)
    for key, entries in gt.items():
        assert entries[-1]["obj_id"] == 22 and all(1 <= e["obj_id"] <= 21 for e in entries[:-1])
        assert len(info[key]) == len(entries)
        for k in range(len(entries)):
            assert (tiny / "mask_visib" / f"{int(key):06d}_{k:06d}.png").is_file()
    assert len(gt["0"]) == TINY.objects + 1
    assert sorted(p.name for p in (tiny / "rgb").iterdir()) == [f"{i:06d}.jpg" for i in range(TINY.frames)]
    rgb = cv2.imread(str(tiny / "rgb" / "000000.jpg"))
    assert rgb.shape == (120, 160, 3)
    depth = cv2.imread(str(tiny / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (120, 160)
    assert cam["0"]["depth_scale"] == DEPTH_SCALE
    K = np.array(cam["0"]["cam_K"]).reshape(3, 3)
    assert K[0, 0] == pytest.approx(80 / np.tan(np.deg2rad(TINY.fov_deg / 2)))
    assert K[0, 2] == pytest.approx(79.5) and K[1, 2] == pytest.approx(59.5)
    # Depth: the tote floor lies camera_height below the camera, depth_mm = value * depth_scale.
    assert depth[60, 80] * DEPTH_SCALE / 1000.0 <= TINY.camera_height_m + 1e-3
    assert np.median(depth[depth > 0]) * DEPTH_SCALE / 1000.0 == pytest.approx(TINY.camera_height_m, abs=0.25)
    log = (tiny / "log.txt").read_text().splitlines()
    assert log[0].startswith("000000: split=train_pick3 action=pick_targeted")
    assert all(line[:6].isdigit() and line[6:8] == ": " for line in log)


def test_pile_inside_tote_and_at_rest(tiny: Path) -> None:
    tote = Tote()
    first, second = _world_positions(tiny, 0)[:-1], _world_positions(tiny, 1)[:-1]
    for pos in first:
        assert tote.contains(pos), pos
    for a, b in zip(first, second, strict=True):  # the gripper is still far above: nothing moves
        assert np.linalg.norm(a - b) < 1e-3
    gt = _json(tiny / "scene_gt.json")
    for a, b in zip(gt["0"][:-1], gt["1"][:-1], strict=True):
        Ra, Rb = np.array(a["cam_R_m2c"]).reshape(3, 3), np.array(b["cam_R_m2c"]).reshape(3, 3)
        assert np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))) < 0.5


def test_settled_pile_velocities(tmp_path: Path) -> None:
    scene = PhysicsScene(CATALOG, tmp_path)
    try:
        rng = np.random.default_rng(5)
        lin, ang = scene.build_pile(choose_objects(CATALOG, rng, 6, 7.0, unique=True), rng)
        assert lin < SETTLE_SPEED and ang < SETTLE_SPIN
        assert scene.max_speeds() == (lin, ang)
        assert len(scene.objects) >= 5  # at most a rare escapee is dropped
        assert all(scene.tote.contains(scene.pose(o.body)[0]) for o in scene.objects)
    finally:
        scene.close()


def test_poses_consistent_with_masks(tiny: Path) -> None:
    gt, cam, info = (_json(tiny / f"{n}.json") for n in ("scene_gt", "scene_camera", "scene_gt_info"))
    checked = 0
    for key in gt:
        K = np.array(cam[key]["cam_K"]).reshape(3, 3)
        for k, (e, i) in enumerate(zip(gt[key][:-1], info[key][:-1], strict=True)):
            R, t = np.array(e["cam_R_m2c"]).reshape(3, 3), np.array(e["cam_t_m2c"]) / 1000.0
            u, v = project_model(np.zeros((1, 3)), R, t, K)[0]
            x, y, w, h = i["bbox_obj"]
            assert x <= u <= x + w and y <= v <= y + h
            if i["visib_fract"] < 0.999:  # fully visible: every model point lies on the mask
                continue
            x, y, w, h = i["bbox_visib"]
            assert x <= u <= x + w and y <= v <= y + h
            mask = _mask(tiny, key, k) > 0
            off = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
            uv = np.rint(project_model(CATALOG.model_points(e["obj_id"], 300), R, t, K)).astype(int)
            assert off[uv[:, 1].clip(0, 119), uv[:, 0].clip(0, 159)].max() <= 1.5  # model points on the mask
            depth = cv2.imread(str(tiny / "depth" / f"{int(key):06d}.png"), cv2.IMREAD_UNCHANGED)
            z = depth[mask] * DEPTH_SCALE / 1000.0
            corners_z = (box_corners(CATALOG[e["obj_id"]].size_m) @ R.T + t)[:, 2]
            assert corners_z.min() - 2e-3 <= z.min() and z.max() <= corners_z.max() + 2e-3
            checked += 1
    assert checked > 0


def test_visibility_matches_mask_counts(tiny: Path) -> None:
    info = _json(tiny / "scene_gt_info.json")
    for key, entries in info.items():
        for k, e in enumerate(entries):
            mask = _mask(tiny, key, k)
            assert set(np.unique(mask)) <= {0, 255}
            count = int((mask > 0).sum())
            assert e["px_count_visib"] == count
            assert 0.0 <= e["visib_fract"] <= 1.0
            assert e["px_count_all"] >= count and e["px_count_valid"] == e["px_count_all"]
            if e["px_count_all"]:
                assert e["visib_fract"] == pytest.approx(count / e["px_count_all"])
            if count:
                ys, xs = np.nonzero(mask)
                assert e["bbox_visib"] == [xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1]
            else:
                assert e["bbox_visib"] == [-1, -1, -1, -1]


def test_silhouettes_equal_full_renders_alone(tmp_path: Path) -> None:
    """The cheap silhouettes equal each body rendered alone over the whole image."""
    rng = np.random.default_rng(11)
    scene = PhysicsScene(CATALOG, tmp_path)
    try:
        scene.build_pile(choose_objects(CATALOG, rng, 8, 7.0, unique=False), rng)
        gripper = Gripper(scene, np.array([0.0, 0.0, scene.tote.floor_z + 0.12]))  # inside, occluding
        camera = Camera.above_tote(120, 90, scene.tote, 1.6, 30.0, tilt_deg=25.0)  # walls occlude
        renderer = Renderer(camera, scene.tote, np.array([0.0, 0.0, 1.0]))
        shapes = {o.key: (o.shape, o.body) for o in scene.objects}
        shapes[GRIPPER_KEY] = (GRIPPER_SHAPE, gripper.body)
        bodies = {k: (s, *_world_pose(scene.client, b)[:2]) for k, (s, b) in shapes.items()}
        renderer.sync(bodies)
        frame = renderer.render()
        silhouettes = renderer.silhouettes(frame)
        assert len(frame.behind_background) > 0  # the tilted view hides something behind a wall
        for key in bodies:
            alone = Renderer(camera, scene.tote, np.array([0.0, 0.0, 1.0]))
            alone.sync({key: bodies[key]})
            expected = alone._render(camera.projection_matrix(), camera.width, camera.height)[2] >= 0
            alone.close()
            got = np.zeros_like(expected)
            silhouettes[key].window(got)[:] = silhouettes[key].mask
            assert np.array_equal(got, expected), key
            if expected.any():
                ys, xs = np.nonzero(expected)
                assert silhouettes[key].bbox == (xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1)
        renderer.close()
    finally:
        scene.close()


def test_deterministic_for_a_seed(tiny: Path, tmp_path: Path) -> None:
    again = generate_sequence(TINY, "train_pick3", 0, tmp_path)
    for name in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json", "log.txt"):
        assert (again.path / name).read_bytes() == (tiny / name).read_bytes()
    for sub in ("rgb/000005.jpg", "depth/000005.png", "mask_visib/000005_000001.png"):
        assert (again.path / sub).read_bytes() == (tiny / sub).read_bytes()
    cfg = GeneratorConfig(resolution=(160, 120), frames=1, objects=4, seed=4)
    other = generate_sequence(cfg, "train_pick3", 0, tmp_path / "other")
    assert _json(other.path / "scene_gt.json")["0"] != _json(tiny / "scene_gt.json")["0"]


@pytest.mark.slow
def test_workers_give_the_same_output(tmp_path: Path) -> None:
    cfg = GeneratorConfig(resolution=(64, 48), frames=2, objects=3, seed=1)
    serial = generate(cfg, tmp_path / "a", ["test_move3"], sequences=2, workers=1, progress=False)
    parallel = generate(cfg, tmp_path / "b", ["test_move3"], sequences=2, workers=2, progress=False)
    assert [r.index for r in parallel] == [0, 1]
    for a, b in zip(serial, parallel, strict=True):
        assert (a.path / "scene_gt.json").read_bytes() == (b.path / "scene_gt.json").read_bytes()
        assert (a.path / "rgb" / "000001.jpg").read_bytes() == (b.path / "rgb" / "000001.jpg").read_bytes()
    assert (serial[0].path / "scene_gt.json").read_bytes() != (serial[1].path / "scene_gt.json").read_bytes()


def test_resume_keeps_finished_sequences_and_redoes_the_rest(tmp_path: Path) -> None:
    cfg = GeneratorConfig(resolution=(64, 48), frames=2, objects=3, seed=5)
    fresh = generate(cfg, tmp_path / "fresh", ["test_move3"], sequences=3, progress=False)
    out = tmp_path / "resumed"
    generate(cfg, out, ["test_move3"], sequences=2, progress=False)
    (out / "test_move3" / "000001" / "log.txt").unlink()  # interrupted before its last write
    kept_file = out / "test_move3" / "000000" / "scene_gt.json"
    kept_mtime = kept_file.stat().st_mtime_ns
    resumed = generate(cfg, out, ["test_move3"], sequences=3, progress=False, resume=True)
    assert [(r.index, r.kept) for r in resumed] == [(0, True), (1, False), (2, False)]
    assert kept_file.stat().st_mtime_ns == kept_mtime
    for a, b in zip(fresh, resumed, strict=True):
        for name in ("scene_gt.json", "log.txt", "rgb/000001.jpg"):
            assert (a.path / name).read_bytes() == (b.path / name).read_bytes()
    other_seed = dataclasses.replace(cfg, seed=6)
    assert not any(r.kept for r in generate(other_seed, out, ["test_move3"], sequences=1, progress=False,
                                            resume=True))
    root = tmp_path / "fresh"
    assert sequence_complete(cfg, "test_move3", 1, root)
    assert not sequence_complete(dataclasses.replace(cfg, frames=3), "test_move3", 1, root)
    assert not sequence_complete(dataclasses.replace(cfg, resolution=(32, 24)), "test_move3", 1, root)
    assert not sequence_complete(dataclasses.replace(cfg, look="marked"), "test_move3", 1, root)


def test_targeted_pick_removes_the_object(tmp_path: Path) -> None:
    cfg = GeneratorConfig(resolution=(64, 48), frames=60, objects=3, seed=0)
    seq = generate_sequence(cfg, "test_pick3", 0, tmp_path).path
    log = (seq / "log.txt").read_text()
    assert "pick_targeted target" in log and "grasp obj_id=" in log and ": removed" in log
    gt = _json(seq / "scene_gt.json")
    counts = [len(gt[str(i)]) - 1 for i in range(cfg.frames)]
    assert counts[0] == 3 and counts[-1] == 2 and counts == sorted(counts, reverse=True)
    assert all(entries[-1]["obj_id"] == 22 for entries in gt.values())
    picked = next(line for line in log.splitlines() if ": removed" in line)
    frame = int(picked[:6])
    lifted = _world_positions(seq, frame - 1)
    assert lifted[-1][2] > Tote().rim_z  # the gripper lifted it out of the tote


def test_untargeted_pick_and_move_actions(tmp_path: Path) -> None:
    cfg = GeneratorConfig(resolution=(64, 48), frames=45, objects=4, seed=2)
    seq = generate_sequence(cfg, "train_pick_bad", 0, tmp_path).path
    log = (seq / "log.txt").read_text()
    assert "pick_untargeted at" in log and ("grasp obj_id=" in log or "grasp failed" in log)
    seq = generate_sequence(cfg, "train_move3", 0, tmp_path).path
    assert "move through" in (seq / "log.txt").read_text()
    tips = [_world_positions(seq, i)[-1] for i in range(cfg.frames)]
    assert min(t[2] for t in tips) < Tote().rim_z  # the gripper goes down into the tote
    start, end = _world_positions(seq, 0)[:-1], _world_positions(seq, cfg.frames - 1)[:-1]
    assert max(np.linalg.norm(a - b) for a, b in zip(start, end, strict=True)) > 0.005  # it pushes


def test_textures_distinct_and_repeatable() -> None:
    textures = [class_texture(o.obj_id, o.proxy_color) for o in CATALOG.objects]
    assert np.array_equal(textures[4], class_texture(5, CATALOG[5].proxy_color))
    for i in range(len(textures)):
        for j in range(i):
            assert not np.array_equal(textures[i], textures[j])
    # Same colour, different class: the pattern still differs.
    assert not np.array_equal(class_texture(1, (200, 0, 0)) > 100, class_texture(2, (200, 0, 0)) > 100)


def _parse_obj(text: str) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int]]]:
    """Vertices (V, 3), texture coordinates (V, 2) and triangles (vertex indices, 0-based) of our OBJ."""
    lines = [line.split() for line in text.splitlines()]
    v = np.array([[float(x) for x in w[1:]] for w in lines if w[0] == "v"])
    vt = np.array([[float(x) for x in w[1:]] for w in lines if w[0] == "vt"])
    faces = [tuple(int(c.split("/")[0]) - 1 for c in w[1:]) for w in lines if w[0] == "f"]
    return v, vt, faces


@pytest.mark.parametrize("kind", ["box", "cylinder"])
def test_proxy_meshes_are_the_primitives_facing_outwards(kind: str) -> None:
    if kind == "box":
        v, vt, faces = _parse_obj(box_obj(np.array([100.0, 60.0, 40.0])))
        assert np.allclose(v.min(0), [-50, -30, -20]) and np.allclose(v.max(0), [50, 30, 20])
    else:
        v, vt, faces = _parse_obj(cylinder_obj(30.0, 80.0))
        radius = np.hypot(v[:, 0], v[:, 1])
        assert np.allclose(np.abs(v[:, 2]), 40.0)  # every vertex on a rim or a cap's centre
        assert np.allclose(radius[radius > 1e-6], 30.0) and (radius < 1e-6).sum() == 2
    assert ((vt >= 0) & (vt <= 1)).all()
    area = np.zeros(3)
    for a, b, c in faces:
        normal = np.cross(v[b] - v[a], v[c] - v[a])  # counter-clockwise seen from outside: points out
        assert normal @ (v[a] + v[b] + v[c]) > 0
        area += normal / 2.0
    assert np.allclose(area, 0.0, atol=1e-6 * np.abs(v).max() ** 2)  # closed: the signed areas cancel


def _mark_centre(shape, R: np.ndarray, camera: Camera, tote: Tote, position: np.ndarray) -> np.ndarray:
    """(x, y) pixel centroid of the black mark pixels of a proxy rendered alone at (R, position)."""
    from scipy.spatial.transform import Rotation

    renderer = Renderer(camera, tote, np.array([0.0, 0.0, 1.0]))
    try:
        renderer.sync({1: (shape, position, Rotation.from_matrix(R).as_quat())})
        frame = renderer.render()
        dark = (frame.labels == 1) & (frame.rgb.astype(int).sum(-1) < 150)
        assert dark.sum() > 10
        rows, cols = np.nonzero(dark)
        return np.array([cols.mean(), rows.mean()])
    finally:
        renderer.close()


def _project_world(camera: Camera, point: np.ndarray) -> np.ndarray:
    x = camera.K @ (camera.R_w2c @ point + camera.t_w2c)
    return x[:2] / x[2]


@pytest.mark.parametrize("kind", ["box", "cylinder"])
def test_marks_move_with_a_half_turn(tmp_path: Path, kind: str) -> None:
    """Seen from above, the top face's black mark sits where the atlas puts it and moves to the other
    side under a half turn about the vertical (the plain proxy would look the same)."""
    info = dataclasses.replace(CATALOG[12 if kind == "box" else 1], proxy_shape=kind,
                               proxy_color=(235, 235, 235))  # light: black marks
    shape = object_shape(info, tmp_path, look="marked")
    assert shape.visual_mesh is not None and shape.texture.name.startswith("atlas_")
    tote = Tote()
    camera = Camera.above_tote(200, 150, tote, 1.0, 30.0)
    half = info.size_m / 2.0
    centre = np.array([0.0, 0.0, tote.floor_z + half[2] + 0.01])
    # Where the mark is in the model frame: the top face's corner 0 (-x, -y) for a box, the cap's dot
    # toward +x for a cylinder.
    mark = np.array([-half[0], -half[1], half[2]]) if kind == "box" else np.array([half[0] / 2, 0.0, half[2]])
    half_turn = np.diag([-1.0, -1.0, 1.0])
    for R in (np.eye(3), half_turn):
        seen = _mark_centre(shape, R, camera, tote, centre)
        here, there = (_project_world(camera, centre + R @ m) for m in (mark, half_turn @ mark))
        assert np.linalg.norm(seen - here) < 0.5 * np.linalg.norm(seen - there)
    plain = object_shape(info, tmp_path, look="plain")
    assert plain.visual_mesh is None and plain.texture.name.startswith("class_")


def test_atlas_marks_every_box_face_in_one_corner() -> None:
    atlas = proxy_atlas(12, (235, 235, 235), "box").astype(int)
    n = atlas.shape[0] // 2
    for face in range(6):
        row, col = divmod(face, 3)
        black = atlas[row * n:(row + 1) * n, col * n:(col + 1) * n].sum(-1) < 100  # (n, n)
        quadrants = [black[:n // 2, :n // 2].sum(), black[:n // 2, n // 2:].sum(),
                     black[n // 2:, :n // 2].sum(), black[n // 2:, n // 2:].sum()]
        assert sorted(quadrants)[-2] == 0 < quadrants[int(np.argmax(quadrants))]  # one quadrant only
    assert np.array_equal(atlas, proxy_atlas(12, (235, 235, 235), "box"))  # repeatable
    with pytest.raises(ValueError, match="box or cylinder"):
        proxy_atlas(1, (0, 0, 0), "sphere")


def test_config_validation_and_splits() -> None:
    assert set(SPLITS) == {"train_pick3", "train_move3", "train_pick_bad", "test_pick3", "test_move3",
                           "test_pick_bad"}
    assert parse_resolution("640x480") == (640, 480)
    with pytest.raises(GeneratorConfigError, match="resolution"):
        parse_resolution("640")
    with pytest.raises(GeneratorConfigError, match="frames"):
        GeneratorConfig(frames=0)
    looks = "faces, tinted, marked, plain"
    with pytest.raises(GeneratorConfigError, match=f"look: must be one of {looks}, got 'shiny'"):
        GeneratorConfig(look="shiny")
    with pytest.raises(ValueError, match="unknown split"):
        generate(TINY, "/nonexistent", ["train_bogus"], sequences=1, progress=False)


def test_command_line(tmp_path: Path, capsys) -> None:
    from motpose_ros.cli import main

    rc = main(["generate", "--out", str(tmp_path), "--split", "test_move3", "--sequences", "1",
               "--frames", "2", "--resolution", "64x48", "--objects", "2", "--no-progress"])
    assert rc == 0
    assert (tmp_path / "test_move3" / "000000" / "rgb" / "000001.jpg").is_file()
    assert " look=faces " in (tmp_path / "test_move3" / "000000" / "log.txt").read_text()
    for flags, look in ((["--plain-proxies"], "plain"), (["--look", "marked"], "marked"),
                        (["--look", "tinted"], "tinted")):
        out = tmp_path / look
        assert main(["generate", "--out", str(out), "--split", "test_move3", "--sequences", "1", "--frames",
                     "2", "--resolution", "64x48", "--objects", "2", *flags, "--no-progress"]) == 0
        assert f" look={look} " in (out / "test_move3" / "000000" / "log.txt").read_text()
    capsys.readouterr()
    assert main(["generate", "--out", str(tmp_path), "--split", "test_move3", "--sequences", "2", "--frames",
                 "2", "--resolution", "64x48", "--objects", "2", "--no-progress", "--resume"]) == 0
    printed = capsys.readouterr().out
    assert "wrote 1 sequences, 2 frames" in printed and "kept 1 finished ones" in printed
    assert (tmp_path / "test_move3" / "000001").is_dir()
    assert main(["generate", "--out", str(tmp_path), "--resolution", "big"]) == 2
    assert "resolution" in capsys.readouterr().err
    assert main(["generate", "--out", str(tmp_path), "--split", "test_pick3", "--objects", "30"]) == 2
    assert "unique objects, at most 21" in capsys.readouterr().err
    assert main(["generate", "--out", str(tmp_path), "--models-dir", str(tmp_path / "none")]) == 2
    assert "models_info.json" in capsys.readouterr().err


def test_bench_measure() -> None:
    from motpose_core.bench.generation import measure

    result = measure(resolution=(64, 48), frames=2, sequences=1, workers=1, objects=2)
    assert result["frames"] == 2 and result["frames_per_s"] > 0 and result["resolution"] == "64x48"


def test_bop_meshes_replace_proxies(tmp_path: Path) -> None:
    import trimesh

    models = tmp_path / "models"
    models.mkdir()
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=50.0)  # a 100 mm ball for object 4, in mm
    mesh.export(models / "obj_000004.ply")
    (models / "models_info.json").write_text(json.dumps(
        {"4": {"diameter": 100.0, "size_x": 100.0, "size_y": 100.0, "size_z": 100.0}}))
    catalog = load_catalog(models_dir=models)
    scene = PhysicsScene(catalog, tmp_path)
    try:
        ball = scene.add_object(4, (0.0, 0.0, scene.tote.floor_z + 0.2), (0, 0, 0, 1))
        assert ball.shape.kind == "mesh" and ball.shape.mesh_file.suffix == ".obj"
        scene.settle()
        resting_z = scene.pose(ball.body)[0][2] - scene.tote.floor_z
        assert resting_z == pytest.approx(0.05, abs=0.005)  # its convex hull collides: it rests on the floor
        camera = Camera.above_tote(80, 60, scene.tote, 2.0, 20.0)
        renderer = Renderer(camera, scene.tote, np.array([0.0, 0.0, 1.0]))
        renderer.sync({ball.key: (ball.shape, *_world_pose(scene.client, ball.body)[:2])})
        frame = renderer.render()
        disk = frame.labels == ball.key
        radius_px = camera.K[0, 0] * 0.05 / (2.0 - resting_z)
        assert disk.sum() == pytest.approx(np.pi * radius_px**2, rel=0.15)
        assert renderer.silhouettes(frame)[ball.key].px_count == disk.sum()
        renderer.close()
    finally:
        scene.close()
