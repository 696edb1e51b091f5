"""Training windows: boundaries, stride, target tensors, K for the resized image, augmentation."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from motpose_core.catalog import load_catalog
from motpose_core.data import load_mask, read_sequence
from motpose_core.data.dataset import (
    RandomLengthCollate,
    WindowDataset,
    collate_windows,
    denormalise_points,
    frame_targets,
    normalise_points,
)
from motpose_core.data.types import Frame, ObjectAnnotation, Sequence
from motpose_core.geometry import project_model
from motpose_core.synth import GeneratorConfig, generate_sequence

CATALOG = load_catalog()
SIZE = (64, 48)


@pytest.fixture(scope="module")
def sequences(tmp_path_factory) -> list[Sequence]:
    out = tmp_path_factory.mktemp("windows")
    cfgs = [GeneratorConfig(resolution=(128, 96), frames=n, objects=4, seed=1) for n in (5, 3)]
    paths = [generate_sequence(cfg, "train_move3", i, out).path for i, cfg in enumerate(cfgs)]
    return [read_sequence(p) for p in paths]


def test_windows_respect_sequence_boundaries_and_stride(sequences) -> None:
    ds = WindowDataset(sequences, window=2, stride=1, image_size=SIZE, catalog=CATALOG)
    assert len(ds) == 4 + 2
    for i in range(len(ds)):
        frames = ds.frames(i)
        assert len({f.scene_id for f in frames}) == 1
        assert [f.im_id for f in frames] == list(range(frames[0].im_id, frames[0].im_id + 2))
    assert len(WindowDataset(sequences, window=2, stride=2, image_size=SIZE, catalog=CATALOG)) == 2 + 1
    four = WindowDataset(sequences, window=4, image_size=SIZE, catalog=CATALOG)
    assert len(four) == 2 and all(f.scene_id == 0 for i in range(2) for f in four.frames(i))
    with pytest.raises(ValueError, match="no sequence has 6 frames"):
        WindowDataset(sequences, window=6, image_size=SIZE, catalog=CATALOG)
    with pytest.raises(ValueError, match="stride"):
        WindowDataset(sequences, window=2, stride=0, catalog=CATALOG)


def test_item_and_collate_shapes(sequences) -> None:
    ds = WindowDataset(sequences, window=3, image_size=SIZE, catalog=CATALOG, min_visib=0.0)
    images, targets = collate_windows([ds[0], ds[1]])
    assert images.shape == (2, 3, 3, 48, 64) and images.dtype == torch.float32
    assert images.min() >= 0.0 and images.max() <= 1.0 and images.std() > 0.01
    assert len(targets) == 2 and all(len(t) == 3 for t in targets)
    t = targets[1][2]
    M = len(t["labels"])
    assert M > 0 and t["labels"].dtype == torch.int64
    assert t["boxes"].shape == (M, 4) and t["keypoints"].shape == (M, 32, 2)
    assert t["R"].shape == (M, 3, 3) and t["t"].shape == (M, 3) and t["K"].shape == (3, 3)
    assert torch.equal(t["labels"], t["obj_ids"] - 1)
    assert (t["scene_id"], t["im_id"]) == (0, 3)
    assert 22 not in t["obj_ids"].tolist()
    frame = ds.frames(1)[2]
    half = frame.K * [[0.5], [0.5], [1]] + [[0, 0, -0.25], [0, 0, -0.25], [0, 0, 0]]  # 128x96 -> 64x48
    assert np.allclose(t["K"].numpy(), half)


def test_targets_match_the_ground_truth(sequences) -> None:
    frame = sequences[0].frames[0]
    t = frame_targets(frame, SIZE, CATALOG, min_visib=0.0)
    kept = [o for o in frame.objects if o.bbox_visib[2] > 0]
    assert len(t["labels"]) == len(kept)
    for i, o in enumerate(kept):
        x, y, w, h = o.bbox_visib
        box = [(x + w / 2) / 128, (y + h / 2) / 96, w / 128, h / 96]
        assert np.allclose(t["boxes"][i].numpy(), box, atol=1e-6)
        assert np.allclose(t["t"][i].numpy(), o.t, atol=1e-6)
        assert np.allclose(t["R"][i].numpy(), o.R, atol=1e-6)
        # The 8 box corners average to the projection of the object's centre (a box projects affinely
        # enough at 2 m that the mean stays within a fraction of a pixel).
        centre = normalise_points(project_model(np.zeros((1, 3)), o.R, o.t, t["K"].numpy()), SIZE)[0]
        assert np.allclose(t["keypoints"][i, :8].mean(0).numpy(), centre, atol=0.01)
        if o.visib_fract > 0.999:  # fully visible: every keypoint corner projects on or near the mask
            mask = load_mask(o)
            uv = np.rint(denormalise_points(t["keypoints"][i].numpy(), (128, 96))).astype(int)
            dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
            assert dist[uv[:, 1].clip(0, 95), uv[:, 0].clip(0, 127)].max() <= 2.0


def test_visibility_threshold_filters_targets(tmp_path: Path) -> None:
    image = tmp_path / "000000.png"
    cv2.imwrite(str(image), np.zeros((48, 64, 3), np.uint8))
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])

    def obj(obj_id: int, visib: float, box) -> ObjectAnnotation:
        box = np.array(box, float)
        return ObjectAnnotation(obj_id, np.eye(3), np.array([0, 0, 1.0]), box, box, visib)

    frame = Frame(0, 0, image, K, (64, 48), objects=[obj(1, 0.2, [0, 0, 8, 8]), obj(2, 0.5, [8, 8, 16, 16]),
                                                     obj(3, 0.9, [-1, -1, -1, -1])])
    t = frame_targets(frame, (64, 48), CATALOG)  # the paper's 30 %
    assert t["obj_ids"].tolist() == [2]
    assert frame_targets(frame, (64, 48), CATALOG, min_visib=0.0)["obj_ids"].tolist() == [1, 2]
    ds = WindowDataset([Sequence(tmp_path, "x", 0, [frame])], window=1, image_size=(32, 24), catalog=CATALOG)
    images, targets = ds[0]
    assert images.shape == (1, 3, 24, 32) and targets[0]["obj_ids"].tolist() == [2]
    assert targets[0]["K"][0, 0] == pytest.approx(50.0)
    empty = frame_targets(Frame(0, 1, image, K, (64, 48)), (64, 48), CATALOG)
    assert empty["boxes"].shape == (0, 4) and empty["keypoints"].shape == (0, 32, 2)
    assert empty["R"].shape == (0, 3, 3) and empty["labels"].shape == (0,)


def test_augment_changes_colours_only(sequences) -> None:
    plain = WindowDataset(sequences, window=2, image_size=SIZE, catalog=CATALOG)
    augmented = WindowDataset(sequences, window=2, image_size=SIZE, catalog=CATALOG, augment=True)
    torch.manual_seed(3)
    (a, ta), (b, tb) = augmented[0], plain[0]
    assert a.shape == b.shape and not torch.allclose(a, b)
    assert a.min() >= 0.0 and a.max() <= 1.0
    assert all(torch.equal(x["keypoints"], y["keypoints"]) for x, y in zip(ta, tb, strict=True))


def test_accepts_paths(sequences) -> None:
    ds = WindowDataset([sequences[0].path.parent], window=2, image_size=SIZE, catalog=CATALOG)
    assert len(ds) == 6


def test_random_length_collate_cuts_every_length_with_the_last_frame_supervised(sequences) -> None:
    ds = WindowDataset(sequences, window=3, image_size=SIZE, catalog=CATALOG, min_visib=0.0)
    items = [ds[0], ds[1]]
    collate = RandomLengthCollate(collate_windows, 3)
    torch.manual_seed(0)
    lengths, last_frames = set(), set()
    for _ in range(60):
        images, targets = collate(items)
        length = images.shape[1]
        lengths.add(length)
        assert images.shape == (2, length, 3, SIZE[1], SIZE[0])
        for b, (full_images, full_targets) in enumerate(items):
            ids = [t["im_id"] for t in targets[b]]
            start = ids[0] - full_targets[0]["im_id"]
            assert ids == list(range(ids[0], ids[0] + length))  # consecutive frames of the window
            assert torch.equal(images[b], full_images[start:start + length])
            kept = full_targets[start:start + length]
            assert all(torch.equal(t["boxes"], f["boxes"]) for t, f in zip(targets[b], kept, strict=True))
            last_frames.add((b, ids[-1]))  # the frame the main outputs (and the loss) are for
    assert lengths == {1, 2, 3}
    assert last_frames == {(b, f.im_id) for b in range(2) for f in ds.frames(b)}  # every frame supervised
    with pytest.raises(ValueError, match="window must be a positive integer"):
        RandomLengthCollate(collate_windows, 0)

