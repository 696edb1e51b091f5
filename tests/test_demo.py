"""`motpose demo` and the overlay drawing: a direct-mode demo on one sample bag writes a readable video
with one frame per image, a contact sheet of the expected size and the result bag and CSV; a missing
shipped checkpoint gives a clear error; `--informed` passes each bag's ground-truth object list to
the node, which then reports only those; the overlay draws a known box where it projects."""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from ros_helpers import foreign_bag, isolate_ros_env

from motpose_core import checkpoint as checkpoint_module
from motpose_core.catalog import load_catalog
from motpose_core.geometry import BOX_EDGES, box_corners, project_model
from motpose_ros.cli import main as cli_main
from motpose_ros.offline import demo
from motpose_ros.offline.bag.reader import BagReader
from motpose_ros.runtime.messages import PoseDetection, detections_from_msg
from motpose_ros.runtime.overlay import draw_detections

isolate_ros_env()

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "bags" / "pick_targeted"


@pytest.fixture(scope="module")
def checkpoint(random_tiny_checkpoint) -> Path:
    return random_tiny_checkpoint


def test_demo_direct_on_one_bag(tmp_path, checkpoint, capsys):
    out = tmp_path / "demo"
    code = cli_main(["demo", "--checkpoint", str(checkpoint), "--bags", str(SAMPLE), "--out", str(out),
                     "--direct", "--score-threshold", "0.0", "--no-progress"])
    assert code == 0
    text = capsys.readouterr().out
    assert "pick_targeted: 30 frames replayed direct" in text and "Table I" in text
    with BagReader(SAMPLE) as reader:
        frames = reader.topics["/camera/color/image_raw/compressed"].count

    video = next(p for p in out.iterdir() if p.stem == "pick_targeted" and p.suffix in (".mp4", ".avi"))
    cap = cv2.VideoCapture(str(video))
    assert cap.isOpened()
    read = []
    while True:
        ok, image = cap.read()
        if not ok:
            break
        read.append(image)
    cap.release()
    assert len(read) == frames == 30
    assert read[0].shape == (240, 320, 3)

    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet is not None and sheet.shape == (2 * 240, 4 * 320, 3)  # 8 frames, 4 columns

    result = out / "pick_targeted_result"
    with BagReader(result) as reader:
        dets = [reader.deserialize(m) for m in reader.messages(["/motpose/detections"])]
    assert len(dets) == frames and sum(len(d.detections) for d in dets) > 0
    assert (out / "pick_targeted_result.csv").read_text().startswith("scene_id,im_id,obj_id")
    catalog = load_catalog()
    first = detections_from_msg(dets[0], catalog)
    assert first and all(1 <= d.obj_id <= catalog.num_classes and d.track_id is not None for d in first)


def _class_counts(bag: Path, topic: str) -> list[Counter]:
    """Per message of a Detection3DArray topic: object id -> detections of it."""
    catalog = load_catalog()
    with BagReader(bag) as reader:
        msgs = [reader.deserialize(m) for m in reader.messages([topic])]
    return [Counter(catalog.resolve(d.results[0].hypothesis.class_id) for d in m.detections) for m in msgs]


def test_bag_known_objects_is_the_ground_truth_list():
    catalog = load_catalog()
    largest: Counter = Counter()
    for counts in _class_counts(SAMPLE, "/ground_truth/detections"):
        largest |= counts
    known = demo.bag_known_objects(SAMPLE, catalog)
    assert len(known) >= 2 and Counter(catalog.resolve(n) for n in known) == largest
    assert all(n in catalog.names for n in known)


def test_informed_demo_reports_only_the_known_objects(tmp_path, checkpoint, capsys):
    out = tmp_path / "demo"
    code = cli_main(["demo", "--checkpoint", str(checkpoint), "--bags", str(SAMPLE), "--out", str(out),
                     "--direct", "--informed", "--score-threshold", "0.0", "--no-progress"])
    assert code == 0
    known = Counter(load_catalog().resolve(n) for n in demo.bag_known_objects(SAMPLE, load_catalog()))
    assert "pick_targeted: informed detection, known_objects [" in capsys.readouterr().out
    per_frame = _class_counts(out / "pick_targeted_result", "/motpose/detections")
    assert len(per_frame) == 30 and any(per_frame)  # threshold 0: every known object is reported
    assert all(counts <= known for counts in per_frame)


def test_informed_demo_needs_ground_truth(tmp_path, checkpoint, capsys):
    bag = foreign_bag(tmp_path / "foreign")
    code = cli_main(["demo", "--checkpoint", str(checkpoint), "--bags", str(bag),
                     "--out", str(tmp_path / "o"), "--direct", "--informed", "--no-progress"])
    assert code == 1
    err = capsys.readouterr().err
    assert str(bag) in err and "ground truth" in err and "Traceback" not in err


def test_missing_shipped_checkpoint_is_named(tmp_path, monkeypatch, capsys):
    missing = tmp_path / "models" / "motpose_lite.pt"
    monkeypatch.setattr(checkpoint_module, "SHIPPED_CHECKPOINT", missing)
    assert cli_main(["demo", "--out", str(tmp_path / "out"), "--direct"]) == 1
    err = capsys.readouterr().err
    assert str(missing) in err and "motpose train --config config/synpick_lite.yaml" in err
    assert "--checkpoint" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_overlay_draws_the_projected_box():
    catalog = load_catalog()
    info = catalog[1]
    K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    R = np.eye(3)
    t = np.array([0.02, -0.01, 0.8])
    image = np.full((480, 640, 3), 40, dtype=np.uint8)
    out = draw_detections(image, [PoseDetection(1, 0.9, R, t, track_id=7)], K, catalog)
    assert out.shape == image.shape and out.dtype == np.uint8
    assert np.array_equal(image, np.full((480, 640, 3), 40, dtype=np.uint8))  # input untouched
    px = project_model(box_corners(info.size_m), R, t, K)
    color = np.array(info.proxy_color, dtype=np.int32)
    for a, b in BOX_EDGES:  # the middle of every projected edge is drawn in the class colour
        u, v = np.round((px[a] + px[b]) / 2).astype(int)
        patch = out[v - 1:v + 2, u - 1:u + 2].reshape(-1, 3).astype(np.int32)
        assert np.abs(patch - color).sum(axis=1).min() < 30, (a, b)
    (x0, y0), (x1, y1) = np.floor(px.min(0)).astype(int) - 3, np.ceil(px.max(0)).astype(int) + 3
    changed = np.any(out != image, axis=2)
    assert changed[y0:y1, x0:x1].any()
    assert not changed[:, :x0].any() and not changed[y1:].any() and not changed[y0 + 3:, x1:].any()
    assert changed[:y0 - 2].any()  # the label above the box


def test_overlay_skips_boxes_behind_the_camera():
    catalog = load_catalog()
    image = np.zeros((48, 64, 3), dtype=np.uint8)
    K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
    out = draw_detections(image, [PoseDetection(2, 0.5, np.eye(3), np.array([0.0, 0.0, -1.0]))], K, catalog)
    assert np.array_equal(out, image)


def test_video_falls_back_to_mjpg_avi(tmp_path, monkeypatch):
    monkeypatch.setattr(demo, "VIDEO_CODECS", (("ZZZZ", ".mp4"), ("MJPG", ".avi")))
    writer, path = demo.open_video(tmp_path / "clip", 10.0, (64, 48))
    for k in range(3):
        writer.write(np.full((48, 64, 3), 60 * k, dtype=np.uint8))
    writer.release()
    assert path == tmp_path / "clip.avi" and not (tmp_path / "clip.mp4").exists()
    cap = cv2.VideoCapture(str(path))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    cap.release()


def test_shipped_checkpoint_is_found_in_a_colcon_install(tmp_path, checkpoint, monkeypatch):
    """Without the model beside the sources, the node, replay, demo and bench take the one that
    `colcon build` installed into the package's share folder (found through the ament index)."""
    from motpose_ros.offline import bench
    from motpose_ros.offline.demo import resolve_checkpoint
    from motpose_ros.runtime.pipeline import find_shipped_checkpoint, shipped_checkpoint

    beside_sources = tmp_path / "src" / "models" / "motpose_lite.pt"
    monkeypatch.setattr(checkpoint_module, "SHIPPED_CHECKPOINT", beside_sources)
    prefix = tmp_path / "install" / "motpose"
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    assert find_shipped_checkpoint() is None
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / "motpose"
    marker.parent.mkdir(parents=True)
    marker.touch()
    installed = prefix / "share" / "motpose" / "models" / "motpose_lite.pt"
    installed.parent.mkdir(parents=True)
    assert find_shipped_checkpoint() is None  # installed package, but no model in its share folder
    with pytest.raises(ValueError, match="shipped model"):
        shipped_checkpoint()
    shutil.copy(checkpoint, installed)
    assert find_shipped_checkpoint() == installed
    assert shipped_checkpoint() == installed
    assert resolve_checkpoint(None) == installed
    assert bench.model_source(None, tmp_path).checkpoint == installed
