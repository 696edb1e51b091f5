"""`motpose replay`: direct mode on a committed sample bag (result bag, CSV, metrics), the real node
(`--through-node`, over DDS in lossless mode) gives the same outputs as direct mode, any rosbag2 bag
works (sqlite3 storage, other topic names, bgr8, no ground truth), and every bad input gives a clear
message and leaves no partial output."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import pytest
from ros_helpers import foreign_bag, isolate_ros_env, message_to_dict
from rosbags.rosbag2 import StoragePlugin, Writer

from motpose_ros.cli import main as cli_main
from motpose_ros.offline.bag.reader import GROUND_TRUTH_TOPIC, BagReader
from motpose_ros.offline.bag.typestore import typestore
from motpose_ros.offline.node_client import private_domain_id
from motpose_ros.offline.replay import ReplaySettings, replay
from motpose_ros.offline.replay_node import PER_FRAME_OUTPUTS, output_topic

isolate_ros_env()

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "bags" / "pick_targeted"
SAMPLES = ("pick_targeted", "pick_untargeted", "move")
IMAGE = "/camera/color/image_raw/compressed"
INFO = "/camera/color/camera_info"


@pytest.fixture(scope="module")
def checkpoint(random_tiny_checkpoint) -> Path:
    return random_tiny_checkpoint


def _settings(checkpoint: Path, **kw) -> ReplaySettings:
    return ReplaySettings(checkpoint, score_threshold=0.0, **kw)


def _read(bag: Path) -> dict[str, list]:
    """topic -> [(log time, rosbags message)] of a bag."""
    out: dict[str, list] = {}
    with BagReader(bag) as reader:
        for m in reader.messages():
            out.setdefault(m.topic, []).append((m.timestamp, reader.deserialize(m)))
    return out


def _csv_rows(path: Path) -> list[list[str]]:
    with path.open() as f:
        return list(csv.reader(f))


def test_sample_bags_are_small_and_complete():
    total = 0
    for name in SAMPLES:
        bag = REPO / "bags" / name
        total += sum(p.stat().st_size for p in bag.iterdir())
        with BagReader(bag) as reader:
            assert reader.topics[IMAGE].count >= 24
            assert reader.topics[INFO].count == reader.topics[IMAGE].count
            assert reader.topics[GROUND_TRUTH_TOPIC].count == reader.topics[IMAGE].count
    assert total < 8 * 2**20


def test_replay_direct_on_sample_bag(tmp_path, checkpoint, capsys):
    out = tmp_path / "result"
    code = cli_main(
        [
            "replay",
            str(SAMPLE),
            "--checkpoint",
            str(checkpoint),
            "--out",
            str(out),
            "--score-threshold",
            "0.0",
            "--no-progress",
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "Table I" in text and "frames replayed (0 skipped)" in text
    result, source = _read(out), _read(SAMPLE)
    frames = len(source[IMAGE])
    for topic, msgs in source.items():  # every input topic is copied unchanged
        assert [t for t, _ in result[topic]] == [t for t, _ in msgs]
    for name in PER_FRAME_OUTPUTS:
        logged = result[output_topic(name)]
        assert [t for t, _ in logged] == [t for t, _ in source[IMAGE]]
    assert len(result[output_topic("label_info")]) == 1
    dets = result[output_topic("detections")]
    for (_, det), (_, image) in zip(dets, source[IMAGE], strict=True):
        assert det.header.stamp == image.header.stamp and det.header.frame_id == image.header.frame_id
    rows = _csv_rows(tmp_path / "result.csv")
    assert rows[0] == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    assert len(rows) - 1 == sum(len(d.detections) for _, d in dets) > 0
    assert {int(r[1]) for r in rows[1:]} <= set(range(frames))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.ros
@pytest.mark.slow
def test_through_node_equals_direct(tmp_path, checkpoint, monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", "199")
    monkeypatch.setenv("ROS_LOCALHOST_ONLY", "1")
    every = _settings(checkpoint, duplicate_iou=1.0)  # the node gets it too: every query of every frame
    direct = replay(SAMPLE, every, out=tmp_path / "direct", progress=False, log=lambda _: None)
    node = replay(
        SAMPLE,
        every,
        out=tmp_path / "node",
        through_node=True,
        progress=False,
        domain_id=private_domain_id(),
        log=lambda _: None,
    )
    assert direct.frames == node.frames > 0
    assert direct.detections == node.detections == direct.frames * 5  # the tiny model's 5 queries
    assert 0.0 < direct.model_seconds < direct.seconds
    assert node.model_seconds is None  # the node's model time is not seen in this process
    assert (os.environ["ROS_DOMAIN_ID"], os.environ["ROS_LOCALHOST_ONLY"]) == ("199", "1")  # restored
    a, b = _read(direct.out), _read(node.out)
    assert sorted(a) == sorted(b)
    from rclpy.serialization import deserialize_message

    from motpose_ros.offline.bag.frames import rclpy_type

    for name, msgtype in PER_FRAME_OUTPUTS.items():
        topic = output_topic(name)
        assert [t for t, _ in a[topic]] == [t for t, _ in b[topic]]
        cls = rclpy_type(msgtype)
        with BagReader(direct.out) as ra, BagReader(node.out) as rb:
            ma = [deserialize_message(m.data, cls) for m in ra.messages([topic])]
            mb = [deserialize_message(m.data, cls) for m in rb.messages([topic])]
        for x, y in zip(ma, mb, strict=True):
            _assert_close(message_to_dict(x), message_to_dict(y))
    ra, rb = _csv_rows(direct.csv), _csv_rows(node.csv)
    assert len(ra) == len(rb)
    for x, y in zip(ra[1:], rb[1:], strict=True):
        assert x[:3] == y[:3]
        np.testing.assert_allclose(
            [float(v) for v in " ".join(x[3:6]).replace(",", " ").split()],
            [float(v) for v in " ".join(y[3:6]).replace(",", " ").split()],
            atol=1e-5,
        )
    assert direct.metrics is not None and node.metrics is not None
    assert direct.metrics["pose"]["mean"] == pytest.approx(node.metrics["pose"]["mean"], abs=1e-6)


def _assert_close(x, y, path: str = "") -> None:
    if isinstance(x, dict):
        assert x.keys() == y.keys(), path
        for k in x:
            _assert_close(x[k], y[k], f"{path}.{k}")
    elif isinstance(x, list):
        assert len(x) == len(y), path
        for i, (u, v) in enumerate(zip(x, y, strict=True)):
            _assert_close(u, v, f"{path}[{i}]")
    elif isinstance(x, float):
        assert x == pytest.approx(y, abs=1e-5), path
    else:
        assert x == y, path


# ---- any bag ----


def test_replay_any_bag_sqlite3(tmp_path, checkpoint, capsys):
    bag = foreign_bag(tmp_path / "foreign")
    res = replay(bag, _settings(checkpoint), progress=False)
    assert res.frames == 4 and res.metrics is None and not res.warnings
    assert res.out == tmp_path / "foreign_replay" and res.csv == tmp_path / "foreign_replay.csv"
    result = _read(res.out)
    assert len(result["/cam/image"]) == 4 and len(result[output_topic("detections")]) == 4
    assert {int(r[1]) for r in _csv_rows(res.csv)[1:]} <= {0, 1, 2, 3}


def test_no_camera_info_warns_and_uses_default_camera(tmp_path, checkpoint):
    bag = foreign_bag(tmp_path / "noinfo", with_info=False)
    notes: list[str] = []
    res = replay(bag, _settings(checkpoint), progress=False, log=notes.append)
    assert res.frames == 4
    assert any("no camera_info" in n and "training camera" in n for n in notes)


def test_unreadable_encoding(tmp_path, checkpoint, capsys):
    bag = foreign_bag(tmp_path / "yuv", encoding="yuv444")
    code = cli_main(["replay", str(bag), "--checkpoint", str(checkpoint), "--no-progress"])
    assert code == 1
    err = capsys.readouterr().err
    assert "cannot read the images on /cam/image" in err and "yuv444" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["yuv"]


def test_ambiguous_image_topic_needs_topic(tmp_path, checkpoint, capsys):
    ts = typestore()
    bag = tmp_path / "two"
    src = foreign_bag(tmp_path / "src", frames=2)
    with BagReader(src) as r, Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {
            n: w.add_connection(n, "sensor_msgs/msg/Image", typestore=ts) for n in ("/a/image", "/b/image")
        }
        for m in r.messages(["/cam/image"]):
            for c in conns.values():
                w.write(c, m.timestamp, m.data)
    assert cli_main(["replay", str(bag), "--checkpoint", str(checkpoint), "--no-progress"]) == 1
    assert "--topic" in capsys.readouterr().err
    assert (
        cli_main(
            ["replay", str(bag), "--checkpoint", str(checkpoint), "--no-progress", "--topic", "/b/image"]
        )
        == 0
    )
    assert capsys.readouterr().out.startswith("2 frames replayed")


@pytest.mark.parametrize("case", ["missing", "truncated", "corrupt", "no_image"])
def test_bad_bags_give_clear_errors_and_no_output(tmp_path, checkpoint, capsys, case):
    bag = tmp_path / "in"
    if case != "missing":
        import shutil

        shutil.copytree(SAMPLE, bag)
        mcap = next(bag.glob("*.mcap"))
        data = bytearray(mcap.read_bytes())
        if case == "truncated":
            mcap.write_bytes(bytes(data[: len(data) * 2 // 3]))
        elif case == "corrupt":
            for i in range(len(data) // 3, len(data) * 2 // 3, 101):
                data[i] ^= 0xA5
            mcap.write_bytes(bytes(data))
        else:
            shutil.rmtree(bag)
            with BagReader(SAMPLE) as r, Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
                topic = r.topics[GROUND_TRUTH_TOPIC]
                c = w.add_connection(topic.name, topic.msgtype, msgdef=topic.msgdef, rihs01=topic.digest)
                for m in r.messages([topic.name]):
                    w.write(c, m.timestamp, m.data)
    before = sorted(p.name for p in tmp_path.iterdir())
    out = tmp_path / "out"
    code = cli_main(["replay", str(bag), "--checkpoint", str(checkpoint), "--out", str(out), "--no-progress"])
    assert code == 1
    err = capsys.readouterr().err
    expected = {
        "missing": "no such bag",
        "truncated": "truncated or corrupt",
        "corrupt": "truncated or corrupt",
        "no_image": "no image topic",
    }[case]
    assert expected in err and str(bag) in err
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_existing_results_are_kept(tmp_path, checkpoint, capsys):
    bag = foreign_bag(tmp_path / "b", frames=2)
    (tmp_path / "b_replay.csv").write_text("precious\n")
    assert cli_main(["replay", str(bag), "--checkpoint", str(checkpoint), "--no-progress"]) == 1
    assert "exists already" in capsys.readouterr().err
    assert (tmp_path / "b_replay.csv").read_text() == "precious\n"
    assert not (tmp_path / "b_replay").exists()
    assert (
        cli_main(["replay", str(bag), "--checkpoint", str(checkpoint), "--no-progress", "--overwrite"]) == 0
    )
    assert _csv_rows(tmp_path / "b_replay.csv")[0][0] == "scene_id"


def test_replay_a_bare_mcap_file(tmp_path, checkpoint):
    """A single .mcap file (no metadata.yaml, so no type digests) replays like its bag folder."""
    mcap_file = next(SAMPLE.glob("*.mcap"))
    res = replay(mcap_file, _settings(checkpoint), out=tmp_path / "result", progress=False)
    result, source = _read(res.out), _read(SAMPLE)
    assert res.frames == len(source[IMAGE])
    assert len(result[output_topic("detections")]) == len(source[IMAGE])
    assert [t for t, _ in result[IMAGE]] == [t for t, _ in source[IMAGE]]


def test_replay_defaults_to_the_shipped_checkpoint(tmp_path, checkpoint, monkeypatch, capsys):
    import motpose_core.checkpoint as ckpt

    monkeypatch.setattr(ckpt, "SHIPPED_CHECKPOINT", checkpoint)
    out = tmp_path / "result"
    assert cli_main(["replay", str(SAMPLE), "--out", str(out), "--no-progress"]) == 0
    assert len(_read(out)[output_topic("detections")]) == len(_read(SAMPLE)[IMAGE])
    monkeypatch.setattr(ckpt, "SHIPPED_CHECKPOINT", tmp_path / "models" / "missing.pt")
    assert cli_main(["replay", str(SAMPLE), "--out", str(tmp_path / "r2"), "--no-progress"]) == 1
    assert "shipped model" in capsys.readouterr().err


# ---- prefetching and precision ---------------------------------------------------------------------

def test_prefetched_keeps_order_and_runs_ahead():
    import threading

    from motpose_ros.offline.bag.frames import prefetched

    produced: list[int] = []
    ahead = threading.Event()

    def items():
        for i in range(6):
            produced.append(i)
            if i == 2:
                ahead.set()
            yield i

    out = []
    for value in prefetched(items(), depth=2):
        if value == 0:
            assert ahead.wait(5.0), "the producer did not run ahead of the consumer"
        out.append(value)
    assert out == list(range(6)) and produced == list(range(6))


def test_prefetched_raises_the_producers_error_and_stops_on_early_exit():
    from motpose_ros.offline.bag.frames import prefetched

    def failing():
        yield 1
        raise ValueError("bad frame 2")

    got = []
    with pytest.raises(ValueError, match="bad frame 2"):
        for value in prefetched(failing()):
            got.append(value)
    assert got == [1]

    produced: list[int] = []

    def endless():
        i = 0
        while True:
            produced.append(i)
            yield i
            i += 1

    for value in prefetched(endless(), depth=2):
        if value == 3:
            break
    count = len(produced)
    assert 4 <= count <= 4 + 3  # the consumer's 4, at most depth + 1 more: the producer stopped
    assert len(produced) == count


def test_replay_settings_pass_the_precision_to_the_node(checkpoint):
    assert _settings(checkpoint).node_params().precision == "auto"
    assert _settings(checkpoint, precision="fp32").node_params().precision == "fp32"
    assert _settings(checkpoint, duplicate_iou=0.5).node_params().duplicate_iou == 0.5


@pytest.mark.parametrize(("flag", "value", "words"), [
    ("--duplicate-iou", "0", "duplicate_iou must be in (0, 1]"),
    ("--score-threshold", "1.5", "score_threshold must be in [0, 1]"),
])
def test_bad_settings_stop_before_the_bag_is_read(tmp_path, checkpoint, capsys, flag, value, words):
    before = sorted(p.name for p in tmp_path.iterdir())
    code = cli_main(["replay", str(SAMPLE), "--checkpoint", str(checkpoint), "--out", str(tmp_path / "out"),
                     flag, value, "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and words in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_private_domains_stay_in_the_range_ros_calls_safe():
    domains = {private_domain_id(pid) for pid in range(1000, 1400)}
    assert domains == set(range(1, 102))  # every pid gets one of 1..101, and each of them is used
    assert private_domain_id() == private_domain_id(os.getpid())
