"""Dense per-pixel targets: class and normalised object coordinates from depth, mask_visib and pose."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from motpose_core.catalog import load_catalog
from motpose_core.data import DataError, read_sequence
from motpose_core.data.dataset import WindowDataset
from motpose_core.data.dense_targets import dense_frame_targets, dense_grid_size
from motpose_core.geometry import project_model
from motpose_core.synth import GeneratorConfig, generate_sequence

CATALOG = load_catalog()
W0, H0 = 160, 120  # on disk
K = np.array([[400.0, 0.0, 79.5], [0.0, 400.0, 59.5], [0.0, 0.0, 1.0]])
BOX = 7  # 008_pudding_box, 138 x 129 x 39 mm, not symmetric
LOW = 2  # 003_cracker_box, 10 % visible, its mask over floor depth (not the object)
FLOOR = 1.0  # metres
SIZE, STRIDE = (80, 60), 4  # model input and dense stride: a 20 x 15 grid, every 8th on-disk pixel


def _rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


R_BOX, T_BOX = _rot_z(30.0), np.array([0.01, -0.02, 0.8])
HALF = CATALOG[BOX].size_m / 2.0


def _face_scene() -> tuple[np.ndarray, np.ndarray]:
    """Depth (H0, W0) metres and the box's visible mask: its -z face turned 30 deg in the image plane,
    facing the camera at depth t_z - half_z, over a floor at FLOOR."""
    z_face = T_BOX[2] - HALF[2]
    u, v = np.meshgrid(np.arange(W0, dtype=float), np.arange(H0, dtype=float))
    camera = np.stack([(u - K[0, 2]) * z_face / K[0, 0], (v - K[1, 2]) * z_face / K[1, 1],
                       np.full_like(u, z_face)], -1)
    local = (camera - T_BOX) @ R_BOX  # (H0, W0, 3) object frame
    mask = (np.abs(local[..., 0]) <= HALF[0]) & (np.abs(local[..., 1]) <= HALF[1])
    return np.where(mask, z_face, FLOOR), mask


def write_face_sequence(path: Path) -> Path:
    """One frame: the box face, a 10 %-visible cracker box, the gripper and a depth hole on the box."""
    for sub in ("rgb", "depth", "mask_visib"):
        (path / sub).mkdir(parents=True)
    depth, box_mask = _face_scene()
    depth[55:62, 75:82] = 0.0  # no measurement inside the box face
    low_mask = np.zeros((H0, W0), bool)
    low_mask[5:20, 5:30] = True
    gripper_mask = np.zeros((H0, W0), bool)
    gripper_mask[100:115, 130:155] = True
    cv2.imwrite(str(path / "rgb" / "000000.png"), np.full((H0, W0, 3), 90, np.uint8))
    cv2.imwrite(str(path / "depth" / "000000.png"), np.rint(depth * 1000 / 0.1).astype(np.uint16))
    poses = [(BOX, R_BOX, T_BOX, 0.95, box_mask), (LOW, np.eye(3), np.array([0.2, 0.15, 0.9]), 0.1, low_mask),
             (22, np.eye(3), np.array([0.1, 0.1, 0.5]), 1.0, gripper_mask)]
    gt, info = [], []
    for k, (obj_id, R, t, visib, mask) in enumerate(poses):
        gt.append({"obj_id": obj_id, "cam_R_m2c": R.reshape(9).tolist(), "cam_t_m2c": (t * 1000).tolist()})
        ys, xs = np.nonzero(mask)
        box = [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
        info.append({"bbox_obj": box, "bbox_visib": box, "visib_fract": visib,
                     "px_count_visib": int(mask.sum())})
        cv2.imwrite(str(path / "mask_visib" / f"000000_{k:06d}.png"), mask.astype(np.uint8) * 255)
    camera = {"cam_K": K.reshape(9).tolist(), "depth_scale": 0.1}
    for name, data in (("scene_gt", gt), ("scene_camera", camera), ("scene_gt_info", info)):
        (path / f"{name}.json").write_text(json.dumps({"0": data}))
    return path


@pytest.fixture
def face(tmp_path: Path) -> Path:
    return write_face_sequence(tmp_path / "train_pick3" / "000000")


def _sampled_pixels() -> tuple[np.ndarray, np.ndarray]:
    """(h, w) on-disk pixel columns and rows every cell reads: its centre, rounded."""
    w, h = dense_grid_size(SIZE, STRIDE)
    us = np.rint((np.arange(w) + 0.5) * W0 / w - 0.5).astype(int)
    vs = np.rint((np.arange(h) + 0.5) * H0 / h - 0.5).astype(int)
    return np.meshgrid(us, vs)


def test_coordinates_are_the_analytic_object_points_of_the_face(face: Path) -> None:
    frame = read_sequence(face).frames[0]
    t = dense_frame_targets(frame, SIZE, STRIDE, CATALOG)
    labels, coords = t["dense_labels"].numpy(), t["dense_coords"].numpy()
    valid = t["dense_coord_mask"].numpy()
    assert labels.shape == (15, 20) and coords.shape == (15, 20, 3) and valid.shape == (15, 20)
    assert labels.dtype == np.uint8 and coords.dtype == np.float16 and valid.dtype == bool
    u, v = _sampled_pixels()
    _, box_mask = _face_scene()
    on_box = box_mask[v, u]
    assert on_box.sum() >= 30
    assert np.array_equal(labels == BOX - 1, on_box)
    hole = (u >= 75) & (u < 82) & (v >= 55) & (v < 62)
    assert hole.any() and not valid[hole].any() and (coords[hole] == 0).all()
    good = on_box & ~hole
    assert np.array_equal(valid & (labels == BOX - 1), good)
    # every valid coordinate is a point of the -z face, inside the box, seen exactly at its pixel
    points = coords[good].astype(np.float64)  # (n, 3) normalised
    assert np.allclose(points[:, 2], -1.0, atol=2e-3) and (np.abs(points) <= 1.0).all()
    uv = project_model(points * HALF, R_BOX, T_BOX, K)
    assert np.abs(uv - np.stack([u[good], v[good]], -1)).max() < 0.05
    assert points[:, 0].max() - points[:, 0].min() > 1.2 and points[:, 1].max() - points[:, 1].min() > 1.2


def test_background_gripper_and_points_off_the_object(face: Path) -> None:
    frame = read_sequence(face).frames[0]
    t = dense_frame_targets(frame, SIZE, STRIDE, CATALOG)
    labels, valid = t["dense_labels"].numpy(), t["dense_coord_mask"].numpy()
    u, v = _sampled_pixels()
    gripper = (u >= 130) & (u < 155) & (v >= 100) & (v < 115)
    low = (u >= 5) & (u < 30) & (v >= 5) & (v < 20)
    assert gripper.any() and (labels[gripper] == CATALOG.num_classes).all()  # the gripper is background
    # a barely visible object is still labelled; its pixels show floor depth, not the object: no coordinates
    assert low.any() and (labels[low] == LOW - 1).all() and not valid[low].any()
    assert set(np.unique(labels).tolist()) == {BOX - 1, LOW - 1, CATALOG.num_classes}
    assert not valid[labels == CATALOG.num_classes].any()


def test_missing_or_mismatched_inputs_are_named(face: Path) -> None:
    depth_file = face / "depth" / "000000.png"
    depth = cv2.imread(str(depth_file), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(depth_file), depth[:60])
    with pytest.raises(DataError, match=r"000000\.png: depth is 160x60 but the frame's image is 160x120"):
        dense_frame_targets(read_sequence(face).frames[0], SIZE, STRIDE, CATALOG)
    depth_file.unlink()
    with pytest.raises(DataError, match=r"000000/depth/000000\.png: missing depth image of frame 0"):
        dense_frame_targets(read_sequence(face).frames[0], SIZE, STRIDE, CATALOG)
    cv2.imwrite(str(depth_file), depth)
    (face / "mask_visib" / "000000_000001.png").unlink()
    with pytest.raises(DataError, match=r"mask_visib/000000_000001\.png: missing visible mask of object 2"):
        dense_frame_targets(read_sequence(face).frames[0], SIZE, STRIDE, CATALOG)


def test_window_dataset_adds_dense_targets_only_when_asked(face: Path) -> None:
    seq = read_sequence(face)
    _, plain = WindowDataset([seq], window=1, image_size=SIZE, catalog=CATALOG)[0]
    assert not any(key.startswith("dense_") for key in plain[0])
    _, dense = WindowDataset([seq], window=1, image_size=SIZE, catalog=CATALOG, dense_stride=STRIDE)[0]
    assert dense[0]["dense_labels"].shape == (15, 20) and dense[0]["dense_coords"].shape == (15, 20, 3)
    assert dense[0]["labels"].tolist() == [BOX - 1]  # the query targets keep the 30 % visibility rule
    with pytest.raises(ValueError, match="dense_stride"):
        WindowDataset([seq], window=1, image_size=SIZE, catalog=CATALOG, dense_stride=-8)


def test_generated_depth_and_poses_agree(tmp_path: Path) -> None:
    """On the generator's frames nearly every object pixel back-projects into its object's box."""
    cfg = GeneratorConfig(resolution=(128, 96), frames=1, objects=4, seed=3)
    frame = read_sequence(generate_sequence(cfg, "train_pick3", 0, tmp_path).path).frames[0]
    t = dense_frame_targets(frame, (128, 96), 8, CATALOG)
    objects = t["dense_labels"] < CATALOG.num_classes
    assert objects.sum() >= 10
    assert t["dense_coord_mask"][objects].float().mean() > 0.98  # 1.0 measured
    assert set(t["dense_labels"][objects].unique().tolist()) <= {o.obj_id - 1 for o in frame.objects}
