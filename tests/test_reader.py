"""The SynPick / BOP reader: round trips with the generator, padded keys, resizing, clear errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from motpose_core.data import (
    DataError,
    find_sequences,
    frame_K,
    load_depth,
    load_image,
    load_mask,
    read_sequence,
    read_split,
)
from motpose_core.geometry import project
from motpose_core.synth import GeneratorConfig, generate_sequence

W, H = 64, 48
K = [500.0, 0.0, 31.5, 0.0, 500.0, 23.5, 0.0, 0.0, 1.0]


def _rot_z(deg: float) -> list[float]:
    a = np.deg2rad(deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return [float(v) for v in R.reshape(9)]


def write_sequence(path: Path, frames: int = 3, pad: int = 0, ext: str = ".jpg") -> Path:
    """A small hand-made BOP/SynPick sequence: two objects and the gripper per frame."""
    for sub in ("rgb", "depth", "mask_visib"):
        (path / sub).mkdir(parents=True, exist_ok=True)
    gt, cam, info = {}, {}, {}
    for i in range(frames):
        key = str(i).zfill(pad)
        cv2.imwrite(str(path / "rgb" / f"{i:06d}{ext}"), np.full((H, W, 3), 40 * i, np.uint8))
        cv2.imwrite(str(path / "depth" / f"{i:06d}.png"), np.full((H, W), 10000, np.uint16))
        gt[key] = [{"cam_R_m2c": _rot_z(10 * i), "cam_t_m2c": [10.0, -5.0, 1000.0 + i], "obj_id": 3},
                   {"cam_R_m2c": _rot_z(0), "cam_t_m2c": [0.0, 0.0, 900.0], "obj_id": 21},
                   {"cam_R_m2c": _rot_z(0), "cam_t_m2c": [0.0, 0.0, 500.0], "obj_id": 22}]
        cam[key] = {"cam_K": K, "depth_scale": 0.1}
        info[key] = [{"bbox_obj": [10, 10, 20, 20], "bbox_visib": [12, 10, 18, 20], "px_count_visib": 300,
                      "visib_fract": 0.75},
                     {"bbox_obj": [30, 5, 10, 10], "bbox_visib": [30, 5, 4, 4], "px_count_visib": 10,
                      "visib_fract": 0.1},
                     {"bbox_obj": [0, 0, 5, 5], "bbox_visib": [0, 0, 5, 5], "px_count_visib": 25,
                      "visib_fract": 1.0}]
        for k in range(3):
            mask = np.zeros((H, W), np.uint8)
            mask[10:30, 12:30] = 255
            cv2.imwrite(str(path / "mask_visib" / f"{i:06d}_{k:06d}.png"), mask)
    for name, data in (("scene_gt", gt), ("scene_camera", cam), ("scene_gt_info", info)):
        (path / f"{name}.json").write_text(json.dumps(data))
    return path


@pytest.fixture
def seq(tmp_path: Path) -> Path:
    return write_sequence(tmp_path / "train_pick3" / "000007")


def _edit(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_reads_frames_objects_and_drops_the_gripper(seq: Path) -> None:
    s = read_sequence(seq)
    assert (s.split, s.scene_id, s.fps) == ("train_pick3", 7, 15.0)
    assert [f.im_id for f in s.frames] == [0, 1, 2]
    f = s.frames[1]
    assert f.image_size == (W, H) and f.depth_scale == 0.1
    assert np.array_equal(f.K, np.array(K).reshape(3, 3))
    assert [o.obj_id for o in f.objects] == [3, 21]  # no gripper (22)
    o = f.objects[0]
    assert np.allclose(o.t, [0.010, -0.005, 1.001])
    assert np.allclose(o.R, np.array(_rot_z(10)).reshape(3, 3))
    assert list(o.bbox_visib) == [12, 10, 18, 20] and o.visib_fract == 0.75 and o.px_count_visib == 300
    assert o.mask_path == seq / "mask_visib" / "000001_000000.png"
    assert load_mask(o).sum() == 20 * 18
    assert load_depth(f)[0, 0] == pytest.approx(1.0)


def test_visibility_threshold(seq: Path) -> None:
    s = read_sequence(seq, min_visib=0.3)  # the paper's threshold
    assert all([o.obj_id for o in f.objects] == [3] for f in s.frames)


def test_padded_keys_and_png_images(tmp_path: Path) -> None:
    s = read_sequence(write_sequence(tmp_path / "000001", frames=2, pad=6, ext=".png"))
    assert [f.im_id for f in s.frames] == [0, 1]
    assert s.frames[1].image_path.name == "000001.png"
    assert [o.obj_id for o in s.frames[1].objects] == [3, 21]


def test_resize_rescales_K(seq: Path) -> None:
    f = read_sequence(seq).frames[0]
    image = load_image(f, (128, 96))
    assert image.shape == (96, 128, 3) and image.dtype == np.uint8
    K2 = frame_K(f, (128, 96))
    point = np.array([[0.02, -0.01, 1.0]])
    # The same 3-D point lands on corresponding pixels (OpenCV pixel centres) at both sizes.
    u1, u2 = project(point, f.K)[0], project(point, K2)[0]
    assert np.allclose((u2 + 0.5), (u1 + 0.5) * 2.0)
    assert np.array_equal(frame_K(f), f.K) and np.array_equal(load_image(f), load_image(f, (W, H)))


def test_find_sequences_at_every_level(seq: Path) -> None:
    write_sequence(seq.parent / "000008", frames=1)
    write_sequence(seq.parent.parent / "test_move3" / "000000", frames=1)
    assert find_sequences(seq) == [seq]
    assert [p.name for p in find_sequences(seq.parent)] == ["000007", "000008"]
    assert len(find_sequences(seq.parent.parent)) == 3
    assert [s.split for s in read_split(seq.parent.parent)] == ["test_move3", "train_pick3", "train_pick3"]
    with pytest.raises(DataError, match="no sequences found"):
        find_sequences(seq / "rgb")


def test_round_trip_with_the_generator(tmp_path: Path) -> None:
    cfg = GeneratorConfig(resolution=(80, 60), frames=3, objects=3, seed=5)
    path = generate_sequence(cfg, "test_pick_bad", 2, tmp_path).path
    s = read_sequence(path)
    gt = json.loads((path / "scene_gt.json").read_text())
    info = json.loads((path / "scene_gt_info.json").read_text())
    assert (s.split, s.scene_id, len(s.frames)) == ("test_pick_bad", 2, 3)
    for f in s.frames:
        entries = gt[str(f.im_id)]
        assert [o.obj_id for o in f.objects] == [e["obj_id"] for e in entries[:-1]]
        assert f.image_size == (80, 60) and f.depth_scale == 0.1
        for k, o in enumerate(f.objects):
            assert np.allclose(o.t * 1000.0, entries[k]["cam_t_m2c"])
            assert o.visib_fract == pytest.approx(info[str(f.im_id)][k]["visib_fract"])
            assert load_mask(o).sum() == o.px_count_visib
        assert load_image(f).shape == (60, 80, 3)


def _error(seq: Path, *needles: str) -> None:
    with pytest.raises(DataError) as err:
        read_sequence(seq)
    for needle in needles:
        assert needle in str(err.value), str(err.value)


def test_missing_files(seq: Path) -> None:
    (seq / "scene_camera.json").unlink()
    _error(seq, "scene_camera.json", "missing")


def test_missing_image(seq: Path) -> None:
    (seq / "rgb" / "000002.jpg").unlink()
    _error(seq, "000002.jpg", "missing image")


def test_inconsistent_list_lengths(seq: Path) -> None:
    _edit(seq / "scene_gt_info.json", lambda d: d["1"].pop())
    _error(seq, "scene_gt_info.json", "frame 1", "parallel")


def test_frame_missing_from_camera_file(seq: Path) -> None:
    _edit(seq / "scene_camera.json", lambda d: d.pop("2"))
    _error(seq, "scene_camera.json", "no entry for frame 2")


def test_bad_rotation(seq: Path) -> None:
    def scale(d):
        d["0"][1]["cam_R_m2c"] = [2.0 * v for v in d["0"][1]["cam_R_m2c"]]
    _edit(seq / "scene_gt.json", scale)
    _error(seq, "scene_gt.json", "frame 0 entry 1", "not a rotation")


def test_bad_matrix_size_and_values(seq: Path) -> None:
    _edit(seq / "scene_gt.json", lambda d: d["1"][0].update(cam_t_m2c=[1.0, 2.0]))
    _error(seq, "scene_gt.json", "cam_t_m2c", "3 numbers")
    _edit(seq / "scene_gt.json", lambda d: d["1"][0].update(cam_t_m2c=[1.0, "x", 3.0]))
    _error(seq, "cam_t_m2c", "numbers only")
    _edit(seq / "scene_camera.json", lambda d: d["0"].update(cam_K=[0.0] * 9))
    _error(seq, "scene_camera.json", "cam_K", "pinhole")


def test_bad_json_and_keys(seq: Path) -> None:
    (seq / "scene_gt.json").write_text("{not json")
    _error(seq, "scene_gt.json", "not valid JSON")
    (seq / "scene_gt.json").write_text(json.dumps([1, 2]))
    _error(seq, "scene_gt.json", "expected an object")
    (seq / "scene_gt.json").write_text(json.dumps({"frame0": []}))
    _error(seq, "scene_gt.json", "'frame0'")


def test_bad_fields(seq: Path) -> None:
    _edit(seq / "scene_gt_info.json", lambda d: d["0"][0].update(visib_fract=1.5))
    _error(seq, "scene_gt_info.json", "visib_fract")
    _edit(seq / "scene_gt_info.json", lambda d: d["0"][0].update(visib_fract=0.5))
    _edit(seq / "scene_gt.json", lambda d: d["0"][0].pop("obj_id"))
    _error(seq, "scene_gt.json", "missing 'obj_id'")
    _edit(seq / "scene_gt.json", lambda d: d["0"][0].update(obj_id=40))
    _error(seq, "unknown obj_id 40")


def test_non_image_files(seq: Path) -> None:
    (seq / "rgb" / "000000.jpg").write_text("not an image")
    _error(seq, "000000.jpg", "not a readable image")
    shutil.copy(seq / "rgb" / "000001.jpg", seq / "rgb" / "000000.jpg")
    s = read_sequence(seq)
    (seq / "rgb" / "000002.jpg").write_bytes(b"\x00" * 10)
    with pytest.raises(DataError, match=r"000002\.jpg: not a readable image"):
        load_image(s.frames[2])
    cv2.imwrite(str(seq / "rgb" / "000002.jpg"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(DataError, match="image is 10x10"):
        load_image(s.frames[2])


def test_not_a_sequence_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not a sequence folder"):
        read_sequence(tmp_path / "nothing")
    (tmp_path / "scene").mkdir()
    with pytest.raises(DataError, match="scene id"):
        read_sequence(tmp_path / "scene")
