"""`motpose replay <bag>`: run the model over every image of a rosbag2 bag, write a result bag and a
BOP results CSV, and print the evaluation metrics when the bag carries ground truth.

Any rosbag2 bag (MCAP or sqlite3) with a sensor_msgs Image or CompressedImage topic works; the
image and camera_info topics are found automatically when unambiguous (`--topic`,
`--camera-info-topic` otherwise). Without camera_info the node's fallback (the checkpoint's
training camera) is used, with a warning.

Two modes give the same outputs:
- direct (default): the node's per-frame processing (`motpose_ros.runtime.pipeline.FramePipeline`: K ->
  temporal reset -> StreamingPredictor -> Tracker -> messages) runs in this process;
- `--through-node`: the real node runs as a subprocess in lossless mode with reliable QoS on the
  environment's ROS_DOMAIN_ID (its topics visible to `ros2 topic echo` beside it), or with
  `--private-domain` on a private, localhost-only one; the bag's messages are published to it
  (camera_info before each image, a bounded number of frames in flight) and what it publishes is
  recorded.
The result bag holds every input topic plus the node's outputs under the node's topic names
(`/motpose/poses`, `/motpose/detections`, `/motpose/detections_2d`, `/motpose/markers`,
`/motpose/label_info`, and `/motpose/debug_image` with `--debug-image`); the i-th output of a topic
is logged at the log time of the i-th processed image. The result bag and the CSV are written
completely or not at all.

This module runs the two modes and the command; the bag input is `motpose_ros.offline.bag.frames`, the
node side of `--through-node` `motpose_ros.offline.replay_node`, the decoding and evaluation of the results
`motpose_ros.offline.replay_results`, and `--measure` is `motpose_ros.offline.bench.measure_replay`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from motpose_core.catalog import CatalogError, load_catalog
from motpose_ros.offline.bag.frames import BagInput, InputFrame, iter_frames, prefetched, scan_bag
from motpose_ros.offline.bag.reader import BagError, BagReader
from motpose_ros.offline.bag.writer import AtomicBagWriter, OutputExistsError, check_destination, temp_sibling
from motpose_ros.offline.replay_node import (
    DEBUG_IMAGE,
    LABEL_INFO,
    PER_FRAME_OUTPUTS,
    PRIVATE_DOMAIN,
    NodeRunner,
    ReplayError,
    node_domain,
    output_topic,
)
from motpose_ros.offline.replay_results import Results
from motpose_ros.runtime.params import NodeParams, validate


@dataclass
class ReplaySettings:
    """What the model and the node are run with (the node gets the same values as parameters)."""

    checkpoint: Path
    catalog: Path | None = None
    device: str = "cpu"
    score_threshold: float = 0.5
    pose_source: str = "regressed"
    known_objects: tuple[str, ...] = ()
    debug_image: bool = False
    precision: str = "auto"
    duplicate_iou: float = NodeParams.duplicate_iou

    def node_params(self) -> NodeParams:
        """The node's parameters for these settings, validated (ParamError naming a bad value)."""
        values = {
            "checkpoint": str(self.checkpoint),
            "catalog": str(self.catalog or ""),
            "device": self.device,
            "score_threshold": self.score_threshold,
            "duplicate_iou": self.duplicate_iou,
            "pose_source": self.pose_source,
            "known_objects": tuple(self.known_objects),
            "precision": self.precision,
            "lossless": True,
            "qos_reliability": "reliable",
            "qos_depth": 100,
        }
        return NodeParams(**{name: validate(name, value) for name, value in values.items()})


@dataclass
class ReplayResult:
    """What a replay wrote and measured."""

    out: Path
    csv: Path
    frames: int
    skipped: int
    detections: int
    seconds: float
    fps: float
    metrics: dict | None = None
    warnings: list[str] = field(default_factory=list)
    model_seconds: float | None = None  # direct mode: time in the model's steps within `seconds`


# ---- the replay ----------------------------------------------------------------------------------


def _copy_inputs(bag: BagReader, writer: AtomicBagWriter) -> None:
    for topic in bag.topics.values():
        writer.add_topic(topic.name, topic.msgtype, topic.msgdef, topic.digest)
    for m in bag.messages():
        writer.write(m.topic, m.timestamp, m.data)


def _register_outputs(writer: AtomicBagWriter, debug_image: bool) -> dict[str, str]:
    outputs = dict(PER_FRAME_OUTPUTS)
    if debug_image:
        outputs[DEBUG_IMAGE[0]] = DEBUG_IMAGE[1]
    for name, msgtype in [*outputs.items(), LABEL_INFO]:
        writer.add_topic(output_topic(name), msgtype)
    return outputs


def default_outputs(bag: Path, out: Path | None, csv: Path | None) -> tuple[Path, Path]:
    bag = Path(bag)
    base = bag.parent if bag.is_file() else bag
    out = Path(out) if out is not None else base.with_name(f"{base.name}_replay")
    csv = Path(csv) if csv is not None else out.with_name(f"{out.name}.csv")
    return out, csv


def replay(
    bag_path: str | Path,
    settings: ReplaySettings,
    out: str | Path | None = None,
    csv: str | Path | None = None,
    through_node: bool = False,
    topic: str | None = None,
    camera_info_topic: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    domain_id: int | None = None,
    log: Callable[[str], None] = print,
) -> ReplayResult:
    """Run the model over every image of `bag_path`; see the module docstring."""
    out_path, csv_path = default_outputs(Path(bag_path), out and Path(out), csv and Path(csv))
    check_destination(out_path, overwrite)
    check_destination(csv_path, overwrite)
    settings.node_params()  # a bad value stops here, before the bag is opened
    try:
        catalog = load_catalog(settings.catalog)
    except CatalogError as exc:
        raise ReplayError(str(exc)) from exc
    notes: list[str] = []
    with BagReader(bag_path) as bag:
        inp = scan_bag(bag, topic, camera_info_topic)
        if inp.camera_info is None:
            notes.append(
                f"warning: {bag.path} has no camera_info topic: using the checkpoint's training camera"
            )
            log(notes[-1])
        tmp_csv = temp_sibling(csv_path)
        try:
            with AtomicBagWriter(out_path, overwrite=overwrite) as writer:
                _copy_inputs(bag, writer)
                outputs = _register_outputs(writer, settings.debug_image)
                run = _run_through_node if through_node else _run_direct
                results, frames, skipped, seconds, window, model_seconds = run(
                    bag, inp, settings, catalog, writer, outputs, progress, domain_id, out_path
                )
                if frames == 0:
                    raise BagError(f"{bag.path}: no image on {inp.image.name} could be decoded")
                results.write_csv(tmp_csv)
            os.replace(tmp_csv, csv_path)
        finally:
            tmp_csv.unlink(missing_ok=True)
    for note in skipped:
        notes.append(f"warning: {note}")
        log(notes[-1])
    metrics = results.evaluate(max(window - 1, 0), settings.score_threshold)
    detections = sum(len(v) for v in results.predictions.values())
    return ReplayResult(
        out_path,
        csv_path,
        frames,
        len(skipped),
        detections,
        seconds,
        frames / seconds if seconds > 0 else 0.0,
        metrics,
        notes,
        model_seconds,
    )


def _bar(inp: BagInput, progress: bool, mode: str):
    return tqdm(total=inp.image.count, desc=f"replay ({mode})", unit="frame", disable=not progress)


def _run_direct(bag, inp, settings, catalog, writer, outputs, progress, domain_id, out_path):
    """The node's per-frame processing (`FramePipeline`) in this process, with the node's parameters."""
    from motpose_ros.runtime import messages
    from motpose_ros.runtime.image_conversion import ImageConversionError
    from motpose_ros.runtime.pipeline import FramePipeline

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pipeline = FramePipeline(settings.node_params(), catalog)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    results = Results(inp, catalog)
    skipped: list[str] = []
    frames, model_ms = 0, 0.0
    t_start = time.perf_counter()
    frames_in = iter_frames(bag, inp, skipped)
    if pipeline.device.type == "cuda":
        # Decoding the next frame overlaps the GPU's work. On the CPU it competes with the model's
        # threads for the same cores: measured 5 % slower on 2 cores (docs/EXPERIMENTS.md).
        frames_in = prefetched(frames_in)
    with _bar(inp, progress, "direct") as bar:
        for frame in frames_in:
            if frame.camera_info is not None:
                with contextlib.suppress(ImageConversionError):  # the node skips it too
                    pipeline.set_camera_info(frame.camera_info[1])
            if frames == 0:
                label = messages.label_info(catalog, _label_header(frame.msg), settings.score_threshold)
                _write_label_info(writer, label, frame.timestamp)
            t0 = time.perf_counter()
            result = pipeline.process(frame.msg.header, frame.rgb, list(outputs))
            seconds = time.perf_counter() - t0
            msgs = result.messages
            _write_outputs(writer, outputs, {k: _serialize(v) for k, v in msgs.items()}, frame.timestamp)
            results.add(frame, result.K, msgs["detections"], msgs["detections_2d"], seconds)
            model_ms += result.model_ms
            frames += 1
            bar.update(1)
    return results, frames, skipped, time.perf_counter() - t_start, pipeline.window, model_ms / 1e3


def _label_header(image_msg):
    from std_msgs.msg import Header

    header = Header(frame_id="")
    header.stamp = image_msg.header.stamp
    return header


def _serialize(msg) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def _write_label_info(writer: AtomicBagWriter, msg, timestamp: int) -> None:
    writer.write(output_topic(LABEL_INFO[0]), timestamp, msg if isinstance(msg, bytes) else _serialize(msg))


def _write_outputs(
    writer: AtomicBagWriter, outputs: dict[str, str], data: dict[str, bytes], timestamp: int
) -> None:
    for name in outputs:
        writer.write(output_topic(name), timestamp, data[name])


def _run_through_node(bag, inp, settings, catalog, writer, outputs, progress, domain_id, out_path):
    from rclpy.serialization import deserialize_message
    from vision_msgs.msg import Detection2DArray, Detection3DArray

    from motpose_ros.runtime.pipeline import K_for_size

    cfg, fallback = _checkpoint_camera(settings.checkpoint)
    results = Results(inp, catalog)
    skipped: list[str] = []
    log_path = out_path.with_name(f".{out_path.name}.node.log")
    pending: dict[int, tuple[InputFrame, float]] = {}  # sent, outputs not written yet
    written = 0
    frames = 0
    camera = None

    def drain(runner: NodeRunner) -> None:
        nonlocal written
        ready = min(runner.count(n) for n in outputs)
        for i in range(written, min(ready, frames)):
            frame, sent_at = pending.pop(i)
            data = {n: runner.pop(n, i) for n in outputs}
            _write_outputs(writer, outputs, data, frame.timestamp)
            det3 = deserialize_message(data["detections"], Detection3DArray)
            det2 = deserialize_message(data["detections_2d"], Detection2DArray)
            received = runner.receive_time(i)
            K_cam, size = frame_camera[i]
            results.add(
                frame,
                K_for_size(K_cam, size, (frame.rgb.shape[1], frame.rgb.shape[0])),
                det3,
                det2,
                (received - sent_at) if received is not None else -1.0,
            )
            written = i + 1

    frame_camera: list[tuple[np.ndarray, tuple[int, int]]] = []
    domain, local_only = node_domain(domain_id)
    try:
        with (
            NodeRunner(settings.node_params(), settings.debug_image, inp, domain, log_path,
                       local_only) as runner,
            _bar(inp, progress, "through node") as bar,
        ):
            runner.wait_ready()
            label = runner.take(LABEL_INFO[0], -1)
            first = True
            t_start = time.perf_counter()
            for frame in iter_frames(bag, inp, skipped):
                if first:
                    _write_label_info(writer, label, frame.timestamp)
                    first = False
                camera = frame.camera or camera
                frame_camera.append(camera or fallback)
                pending[frames] = (frame, runner.send(frame, frames))
                frames += 1
                drain(runner)
                bar.update(1)
            runner.finish(frames)
            drain(runner)
            seconds = time.perf_counter() - t_start
        log_path.unlink(missing_ok=True)
    except ReplayError:
        raise
    except BaseException:
        log_path.unlink(missing_ok=True)
        raise
    return results, frames, skipped, seconds, cfg.window if cfg.temporal_fusion else 1, None


def _checkpoint_camera(checkpoint: Path):
    """(model config, fallback camera) of a checkpoint, without building the model."""
    from motpose_core.checkpoint import CheckpointError, read_checkpoint
    from motpose_ros.runtime.pipeline import fallback_camera

    try:
        _, cfg, extra = read_checkpoint(checkpoint)
    except CheckpointError as exc:
        raise ReplayError(str(exc)) from exc
    return cfg, fallback_camera(cfg, extra)


# ---- command line --------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from motpose_ros.runtime.params import PRECISIONS

    parser.add_argument("bag", type=Path, help="a rosbag2 bag (folder or .mcap / .db3 file)")
    parser.add_argument("--checkpoint", type=Path,
                        help="MOTPose checkpoint (.pt; default: the shipped models/motpose_lite.pt)")
    parser.add_argument("--out", type=Path, help="result bag (default <bag>_replay next to the bag)")
    parser.add_argument("--csv", type=Path, help="BOP results CSV (default <result bag>.csv)")
    parser.add_argument(
        "--through-node",
        action="store_true",
        help="run the real motpose_node as a subprocess and record what it publishes",
    )
    parser.add_argument("--topic", help="image topic (default: the only Image / CompressedImage topic)")
    parser.add_argument("--camera-info-topic", help="camera_info topic (default: found automatically)")
    parser.add_argument("--catalog", type=Path, help="object catalogue YAML")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS,
                        help="compute precision (auto: bf16 where the CPU / GPU has bf16 units, else fp32)")
    parser.add_argument("--score-threshold", type=float, default=0.5)
    parser.add_argument("--duplicate-iou", type=float, default=NodeParams.duplicate_iou,
                        help="same-class boxes overlapping with a larger IoU are one detection "
                             "(the node's duplicate_iou; 1 = no suppression)")
    parser.add_argument("--pose-source", default="regressed", choices=("regressed", "pnp"))
    parser.add_argument(
        "--known-objects", nargs="*", default=[], help="informed detection: object names / ids"
    )
    parser.add_argument("--debug-image", action="store_true", help="also record the node's debug overlay")
    parser.add_argument("--domain-id", type=int,
                        help="DDS domain for --through-node (default: the environment's ROS_DOMAIN_ID)")
    parser.add_argument("--private-domain", action="store_true",
                        help="--through-node on a private, localhost-only DDS domain")
    parser.add_argument("--overwrite", action="store_true", help="replace existing result files")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--measure",
        type=Path,
        metavar="JSON",
        help="instead: benchmark direct replay vs the model's rate and write JSON",
    )


def run(args: argparse.Namespace) -> int:
    from motpose_core.checkpoint import CheckpointError
    from motpose_ros.runtime.params import ParamError
    from motpose_ros.runtime.pipeline import shipped_checkpoint

    try:
        args.checkpoint = args.checkpoint or shipped_checkpoint()
    except ValueError as exc:
        print(f"motpose replay: error: {exc}", file=sys.stderr)
        return 1
    try:
        if args.measure is not None:
            from motpose_core.eval.report import write_json
            from motpose_ros.offline.bench import measure_replay

            result = measure_replay(
                args.bag, args.checkpoint, args.device, repeats=3, precision=args.precision
            )
            write_json(args.measure, result)
            print(
                f"replay {result['replay_fps']:.2f} frames/s, model {result['model_fps']:.2f} frames/s "
                f"(ratio {result['ratio']:.2f}; in the loop {result['ratio_in_loop']:.2f}); "
                f"written to {args.measure}"
            )
            return 0
        settings = ReplaySettings(
            args.checkpoint,
            args.catalog,
            args.device,
            args.score_threshold,
            args.pose_source,
            tuple(args.known_objects),
            args.debug_image,
            args.precision,
            args.duplicate_iou,
        )
        res = replay(
            args.bag,
            settings,
            args.out,
            args.csv,
            args.through_node,
            args.topic,
            args.camera_info_topic,
            args.overwrite,
            not args.no_progress,
            PRIVATE_DOMAIN if args.private_domain else args.domain_id,
            log=lambda text: print(text, file=sys.stderr),
        )
    except (BagError, ReplayError, CheckpointError, ParamError, CatalogError, OutputExistsError) as exc:
        print(f"motpose replay: error: {exc}", file=sys.stderr)
        return 1
    print(
        f"{res.frames} frames replayed ({res.skipped} skipped), {res.detections} detections, "
        f"{res.fps:.2f} frames/s"
    )
    print(f"result bag: {res.out}\nresults CSV: {res.csv}")
    if res.metrics is not None:
        from motpose_core.eval.report import format_report

        print(format_report(res.metrics))
    return 0
