"""`motpose bag convert`: a SynPick-format sequence written by hand becomes a rosbag2 MCAP bag whose
every message, read back with rosbags and independently with the mcap reader, matches the source;
bag reading errors (missing, not a bag, truncated, corrupt, no image topic) are clear; result bags
are written completely or not at all."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from motpose_core.catalog import load_catalog
from motpose_ros.cli import main as cli_main
from motpose_ros.offline.bag.convert import (
    CAMERA_INFO_TOPIC,
    COMPRESSED_TOPIC,
    FRAME_ID,
    IMAGE_TOPIC,
    annotations_from_msgs,
    frame_im_id,
    parse_start_time,
)
from motpose_ros.offline.bag.reader import (
    GROUND_TRUTH_2D_TOPIC,
    GROUND_TRUTH_TOPIC,
    BagError,
    BagReader,
    select_camera_info_topic,
    select_image_topic,
)
from motpose_ros.offline.bag.writer import AtomicBagWriter, OutputExistsError

FPS = 15.0
START = "1700000000.5"
START_NS = 1_700_000_000_500_000_000
W, H = 64, 48


def _rot(seed: int) -> np.ndarray:
    return Rotation.random(random_state=seed).as_matrix()


def write_sequence(root: Path, split: str = "test_pick3", scene_id: int = 3, frames: int = 4) -> Path:
    """A SynPick-style sequence on disk (datasets.md): jpg images, scene_gt / camera / gt_info JSON,
    two objects (the second picked away after frame 1) and the gripper (id 22) last in every list."""
    seq = root / split / f"{scene_id:06d}"
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    rng = np.random.default_rng(scene_id)
    K = [80.0, 0.0, 31.5, 0.0, 82.0, 23.5, 0.0, 0.0, 1.0]
    gt, cam, info = {}, {}, {}
    for i in range(frames):
        img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        cv2.imwrite(str(seq / "rgb" / f"{i:06d}.jpg"), img)
        cv2.imwrite(str(seq / "depth" / f"{i:06d}.png"), np.full((H, W), 10000, np.uint16))
        objs = [
            (3, _rot(10 * i + 1), [10.0 * i, -20.0, 900.0]),
            (14, _rot(10 * i + 2), [-50.0, 30.0, 1000.0]),
        ]
        if i >= 2:
            objs = objs[:1]
        objs.append((22, np.eye(3), [0.0, 0.0, 500.0]))
        gt[str(i)] = [{"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t, "obj_id": o} for o, R, t in objs]
        info[str(i)] = [
            {
                "bbox_obj": [1 + k, 2 + i, 20, 15],
                "bbox_visib": [3 + k, 4 + i, 10 + k, 9],
                "px_count_all": 300,
                "px_count_valid": 300,
                "px_count_visib": 100 + k,
                "visib_fract": 0.25 + 0.125 * k + 0.01 * i,
            }
            for k in range(len(objs))
        ]
        cam[str(i)] = {
            "cam_K": K,
            "depth_scale": 0.1,
            "cam_R_w2c": np.eye(3).reshape(-1).tolist(),
            "cam_t_w2c": [0.0, 0.0, 0.0],
        }
    (seq / "scene_gt.json").write_text(json.dumps(gt))
    (seq / "scene_camera.json").write_text(json.dumps(cam))
    (seq / "scene_gt_info.json").write_text(json.dumps(info))
    return seq


@pytest.fixture
def sequence(tmp_path):
    from motpose_core.data.reader import read_sequence

    path = write_sequence(tmp_path / "data")
    return read_sequence(path, catalog=load_catalog())


def _convert(source: Path, out: Path, *extra: str) -> int:
    return cli_main(["bag", "convert", str(source), str(out), "--start-time", START, "--no-progress", *extra])


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _expected_stamp(im_id: int) -> int:
    return START_NS + round(im_id * 1e9 / FPS)


def _source_rgb(frame) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(frame.image_path)), cv2.COLOR_BGR2RGB)


def _check_gt(objects, frame) -> None:
    assert [o.obj_id for o in objects] == [o.obj_id for o in frame.objects]
    for got, want in zip(objects, frame.objects, strict=True):
        np.testing.assert_allclose(got.R, want.R, atol=1e-9)
        np.testing.assert_allclose(got.t, want.t, atol=1e-12)
        np.testing.assert_allclose(got.bbox_visib, want.bbox_visib, atol=1e-12)
        assert got.visib_fract == pytest.approx(want.visib_fract, abs=1e-12)


def _check_3d_fields(det3d, frame, catalog) -> None:
    assert len(det3d.detections) == len(frame.objects)
    for det, obj in zip(det3d.detections, frame.objects, strict=True):
        info = catalog[obj.obj_id]
        assert det.results[0].hypothesis.class_id == info.name
        assert det.results[0].hypothesis.score == 1.0
        assert [det.bbox.size.x, det.bbox.size.y, det.bbox.size.z] == pytest.approx(list(info.size_m))
        assert det.bbox.center.position.z == pytest.approx(obj.t[2])
        assert det.header.frame_id == FRAME_ID
        assert det.id == f"{obj.obj_id}-0"


def _read_rosbags(bag: Path) -> dict[str, dict[int, object]]:
    """topic -> header stamp -> message, checking log time == header stamp."""
    out: dict[str, dict[int, object]] = {}
    with BagReader(bag) as reader:
        for m in reader.messages():
            msg = reader.deserialize(m)
            assert _stamp_ns(msg.header.stamp) == m.timestamp
            out.setdefault(m.topic, {})[m.timestamp] = msg
    return out


@pytest.mark.parametrize("compressed", [False, True])
def test_convert_roundtrip_rosbags(tmp_path, sequence, compressed, capsys):
    catalog = load_catalog()
    out = tmp_path / "bags"
    assert _convert(sequence.path.parent, out, *(["--compressed"] if compressed else [])) == 0
    assert "4 frames written" in capsys.readouterr().out
    bag = out / "test_pick3_000003"
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    assert meta["custom_data"]["motpose.scene_id"] == "3"
    image_topic = COMPRESSED_TOPIC if compressed else IMAGE_TOPIC
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts == {image_topic: 4, CAMERA_INFO_TOPIC: 4, GROUND_TRUTH_TOPIC: 4, GROUND_TRUTH_2D_TOPIC: 4}

    msgs = _read_rosbags(bag)
    assert len(sequence.frames) == 4
    for frame in sequence.frames:
        stamp = _expected_stamp(frame.im_id)
        assert frame_im_id(stamp, FPS, START_NS) == frame.im_id
        image = msgs[image_topic][stamp]
        assert image.header.frame_id == FRAME_ID
        if compressed:
            assert image.format == "jpeg"
            assert bytes(image.data) == Path(frame.image_path).read_bytes()
        else:
            assert (image.encoding, image.width, image.height, image.step) == ("rgb8", W, H, 3 * W)
            np.testing.assert_array_equal(np.asarray(image.data).reshape(H, W, 3), _source_rgb(frame))
        info = msgs[CAMERA_INFO_TOPIC][stamp]
        assert (info.width, info.height) == frame.image_size == (W, H)
        np.testing.assert_allclose(info.k.reshape(3, 3), frame.K)
        np.testing.assert_allclose(info.p.reshape(3, 4)[:, :3], frame.K)
        det3d, det2d = msgs[GROUND_TRUTH_TOPIC][stamp], msgs[GROUND_TRUTH_2D_TOPIC][stamp]
        _check_3d_fields(det3d, frame, catalog)
        _check_gt(annotations_from_msgs(det3d, det2d, catalog), frame)
    assert [len(msgs[GROUND_TRUTH_TOPIC][_expected_stamp(i)].detections) for i in range(4)] == [2, 2, 1, 1]


def test_convert_roundtrip_mcap_reader(tmp_path, sequence):
    """Independent check with the mcap library and its ROS 2 decoder (schemas from the file itself)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    catalog = load_catalog()
    assert _convert(sequence.path, tmp_path / "bags", "--name", "one") == 0
    files = list((tmp_path / "bags" / "one").glob("*.mcap"))
    assert len(files) == 1
    seen: dict[str, dict[int, object]] = {}
    with files[0].open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} <= {"zstd", "lz4"}
        assert all(c.compression for c in summary.chunk_indexes)
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            assert message.log_time == _stamp_ns(decoded.header.stamp)
            seen.setdefault(channel.topic, {})[message.log_time] = decoded
    for frame in sequence.frames:
        stamp = _expected_stamp(frame.im_id)
        image = seen[IMAGE_TOPIC][stamp]
        assert image.encoding == "rgb8" and image.header.frame_id == FRAME_ID
        np.testing.assert_array_equal(
            np.frombuffer(image.data, np.uint8).reshape(H, W, 3), _source_rgb(frame)
        )
        np.testing.assert_allclose(np.reshape(seen[CAMERA_INFO_TOPIC][stamp].k, (3, 3)), frame.K)
        det3d, det2d = seen[GROUND_TRUTH_TOPIC][stamp], seen[GROUND_TRUTH_2D_TOPIC][stamp]
        _check_3d_fields(det3d, frame, catalog)
        _check_gt(annotations_from_msgs(det3d, det2d, catalog), frame)


def test_convert_split_dir_makes_one_bag_per_sequence(tmp_path):
    data = tmp_path / "data"
    write_sequence(data, scene_id=1, frames=2)
    write_sequence(data, scene_id=2, frames=3)
    assert _convert(data / "test_pick3", tmp_path / "bags", "--compressed") == 0
    assert sorted(p.name for p in (tmp_path / "bags").iterdir()) == ["test_pick3_000001", "test_pick3_000002"]
    with BagReader(tmp_path / "bags" / "test_pick3_000002") as reader:
        assert reader.topics[COMPRESSED_TOPIC].count == 3


def test_convert_refuses_to_overwrite(tmp_path, capsys):
    seq = write_sequence(tmp_path / "data", frames=2)
    out = tmp_path / "bags"
    assert _convert(seq, out) == 0
    before = (out / "test_pick3_000003" / "metadata.yaml").read_text()
    assert _convert(seq, out) == 1
    assert "exists already" in capsys.readouterr().err
    assert (out / "test_pick3_000003" / "metadata.yaml").read_text() == before
    assert _convert(seq, out, "--overwrite", "--compressed") == 0
    assert sorted(p.name for p in out.iterdir()) == ["test_pick3_000003"]
    with BagReader(out / "test_pick3_000003") as reader:
        assert COMPRESSED_TOPIC in reader.topics


def test_convert_errors(tmp_path, capsys):
    assert _convert(tmp_path / "missing", tmp_path / "bags") == 1
    assert "missing" in capsys.readouterr().err
    with pytest.raises(ValueError, match="start-time"):
        parse_start_time("soon")


def test_convert_bad_image_leaves_nothing(tmp_path, capsys):
    seq = write_sequence(tmp_path / "data", frames=3)
    (seq / "rgb" / "000002.jpg").write_bytes(b"not a jpeg")
    assert _convert(seq, tmp_path / "bags") == 1
    assert "000002.jpg" in capsys.readouterr().err
    assert list((tmp_path / "bags").iterdir()) == []


# ---- reading and validation ----


@pytest.fixture
def small_bag(tmp_path) -> Path:
    seq = write_sequence(tmp_path / "data", frames=3)
    assert _convert(seq, tmp_path / "bags", "--name", "small") == 0
    return tmp_path / "bags" / "small"


def test_reader_errors(tmp_path, small_bag):
    with pytest.raises(BagError, match="no such bag"):
        BagReader(tmp_path / "nothing")
    with pytest.raises(BagError, match=r"no metadata\.yaml"):
        BagReader(tmp_path / "data")
    mcap = next(small_bag.glob("*.mcap"))
    with BagReader(mcap) as reader:  # a bare .mcap file is a bag too
        assert IMAGE_TOPIC in reader.topics
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match="truncated or corrupt"), BagReader(small_bag) as reader:
        list(reader.messages())


def test_reader_corrupt_chunks(small_bag):
    mcap = next(small_bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    for i in range(200, len(data) // 2, 97):
        data[i] ^= 0x5A
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match="truncated or corrupt"), BagReader(small_bag) as reader:
        list(reader.messages())


def test_topic_selection(tmp_path, small_bag):
    with BagReader(small_bag) as reader:
        assert select_image_topic(reader).name == IMAGE_TOPIC
        assert select_camera_info_topic(reader, IMAGE_TOPIC).name == CAMERA_INFO_TOPIC
        with pytest.raises(BagError, match="no topic /nope"):
            select_image_topic(reader, "/nope")
        with pytest.raises(BagError, match="not an Image"):
            select_image_topic(reader, CAMERA_INFO_TOPIC)
    only_gt = tmp_path / "gt_only"
    with BagReader(small_bag) as reader, AtomicBagWriter(only_gt) as out:
        topic = reader.topics[GROUND_TRUTH_TOPIC]
        out.add_topic(topic.name, topic.msgtype, topic.msgdef, topic.digest)
        for m in reader.messages([GROUND_TRUTH_TOPIC]):
            out.write(m.topic, m.timestamp, m.data)
    with BagReader(only_gt) as reader:
        assert reader.topics[GROUND_TRUTH_TOPIC].count == 3
        assert select_camera_info_topic(reader, IMAGE_TOPIC) is None
        with pytest.raises(BagError, match="no image topic"):
            select_image_topic(reader)


def test_several_image_topics_are_ambiguous(tmp_path, small_bag):
    two = tmp_path / "two"
    with BagReader(small_bag) as reader, AtomicBagWriter(two) as out:
        for name in ("/a/image_raw", "/b/image_raw"):
            out.add_topic(name, "sensor_msgs/msg/Image")
            for m in reader.messages([IMAGE_TOPIC]):
                out.write(name, m.timestamp, m.data)
    with BagReader(two) as reader:
        with pytest.raises(BagError, match=r"several image topics.*--topic"):
            select_image_topic(reader)
        assert select_image_topic(reader, "/b/image_raw").name == "/b/image_raw"


def test_atomic_writer_failure_keeps_existing(tmp_path, small_bag):
    before = sorted(p.name for p in small_bag.iterdir())
    with pytest.raises(OutputExistsError):
        AtomicBagWriter(small_bag).__enter__()
    with pytest.raises(RuntimeError, match="boom"), AtomicBagWriter(small_bag, overwrite=True) as out:
        out.add_topic("/x", "sensor_msgs/msg/Image")
        raise RuntimeError("boom")
    assert sorted(p.name for p in small_bag.iterdir()) == before
    assert sorted(p.name for p in small_bag.parent.iterdir()) == ["small"]
    with BagReader(small_bag) as reader:
        assert reader.topics[IMAGE_TOPIC].count == 3
