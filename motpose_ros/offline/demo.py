"""`motpose demo`: replay the sample bags through the real node and write overlay videos and a contact sheet.

For each bag (default: every bag under bags/) the shipped checkpoint models/motpose_lite.pt (or
--checkpoint) runs over the images through `motpose_node` (`--direct`: the node's processing in this
process, same outputs); the result bag and BOP results CSV go to the output folder and the metrics
are printed when the bag carries ground truth. From each result bag the recorded
`/motpose/detections` poses are drawn over its images with K from its camera_info (projected 3-D
boxes in the catalogue's class colours, with labels, as the paper's Figure 3) into `<bag>.mp4`
(mp4v; `<bag>.avi` with MJPG where the mp4v codec is unavailable), and a grid of frames spread
across all bags into `contact_sheet.png`.

`--informed` runs the paper's bin-picking scenario: each bag's object list (every object of its
ground truth, repeated as often as it appears at once) is passed to the node as `known_objects`, as
a grasp planner that knows the bin's contents would; the node then reports at most that many of each.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from motpose_core.catalog import CatalogError, ObjectCatalog, load_catalog
from motpose_core.eval.informed import frames_known_objects

REPO = Path(__file__).resolve().parents[2]
SAMPLE_BAGS = REPO / "bags"
DEFAULT_OUT = Path("out") / "demo"
DEFAULT_FPS = 15.0
SHEET_COLUMNS = 4
VIDEO_CODECS = (("mp4v", ".mp4"), ("MJPG", ".avi"))  # preferred first
Camera = tuple[np.ndarray, tuple[int, int]]  # K (3, 3) and the (W, H) it is for


class DemoError(RuntimeError):
    """The demo cannot run (missing checkpoint, no bags, no video codec); the message says why."""


def resolve_checkpoint(path: Path | None) -> Path:
    """The given checkpoint or the shipped one; a clear error naming the file when it is missing."""
    from motpose_core import checkpoint
    from motpose_ros.runtime.pipeline import find_shipped_checkpoint

    if path is not None:
        if not path.is_file():
            raise DemoError(f"{path}: checkpoint not found")
        return path
    shipped = find_shipped_checkpoint()
    if shipped is None:
        expected = checkpoint.SHIPPED_CHECKPOINT
        raise DemoError(
            f"the shipped checkpoint {expected} does not exist: it comes with the repository (update your "
            "clone), or train one with `motpose train --config config/synpick_lite.yaml` and copy "
            f"runs/synpick_lite/best.pt to {expected}; or pass --checkpoint FILE")
    return shipped


def sample_bags() -> list[Path]:
    """Every rosbag2 folder under bags/, sorted by name."""
    return sorted(p for p in SAMPLE_BAGS.iterdir() if (p / "metadata.yaml").is_file()) \
        if SAMPLE_BAGS.is_dir() else []


def bag_known_objects(bag: Path, catalog: ObjectCatalog) -> tuple[str, ...]:
    """A bag's object list from its ground truth: each name as often as it appears in any one frame."""
    from motpose_ros.offline.bag.reader import GROUND_TRUTH_TOPIC, BagReader

    def frame_ids(message) -> list[int]:
        """The object ids of one ground-truth Detection2DArray."""
        return [catalog.resolve(d.results[0].hypothesis.class_id)
                for d in reader.deserialize(message).detections if d.results]

    with BagReader(bag) as reader:
        messages = reader.messages([GROUND_TRUTH_TOPIC]) if GROUND_TRUTH_TOPIC in reader.topics else []
        known = frames_known_objects(frame_ids(m) for m in messages)
    if not known:
        raise DemoError(f"{bag}: --informed takes the object list from the bag's ground truth "
                        f"({GROUND_TRUTH_TOPIC}), and the bag has none; pass --known-objects NAME ... "
                        "to motpose replay instead")
    return tuple(catalog[obj_id].name for obj_id in sorted(known.elements()))


# ---- video ------------------------------------------------------------------------------------------


def open_video(stem: Path, fps: float, size: tuple[int, int]) -> tuple[cv2.VideoWriter, Path]:
    """A VideoWriter for `stem`.mp4 (mp4v), else `stem`.avi (MJPG); size = (W, H)."""
    for fourcc, suffix in VIDEO_CODECS:
        path = stem.with_suffix(suffix)
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
        if writer.isOpened():
            return writer, path
        writer.release()
        path.unlink(missing_ok=True)
    raise DemoError(f"OpenCV cannot write {stem}.mp4 (mp4v) or {stem}.avi (MJPG): no video codec")


def bag_fps(custom: dict[str, str], stamps: list[int]) -> float:
    """The bag's frame rate: our converter's metadata, else the median log-time step, else 15."""
    try:
        fps = float(custom["motpose.fps"])
        if fps > 0:
            return fps
    except (KeyError, ValueError):
        pass
    steps = np.diff(np.asarray(stamps, dtype=np.float64))
    steps = steps[steps > 0]
    return float(1e9 / np.median(steps)) if steps.size else DEFAULT_FPS


# ---- result bag -> overlay frames ----------------------------------------------------------------------


def image_camera(info, fallback: Camera) -> Camera:
    """K and its image size from a sensor_msgs/CameraInfo; `fallback` when there is none or it is invalid."""
    from motpose_ros.runtime.image_conversion import ImageConversionError, camera_info_to_K

    if info is None:
        return fallback
    try:
        return camera_info_to_K(info), (int(info.width), int(info.height))
    except ImageConversionError:
        return fallback


def overlay_frames(result_bag: Path, catalog: ObjectCatalog, fallback: Camera) -> Iterator[np.ndarray]:
    """The overlay (H, W, 3) RGB of each image of a result bag, drawn from its /motpose/detections.

    Detections are paired with images by log time (replay logs the i-th output at the i-th image's);
    K is the image's camera_info, else `fallback` rescaled to the image.
    """
    from motpose_ros.offline.bag.frames import iter_frames, scan_bag
    from motpose_ros.offline.bag.reader import BagReader
    from motpose_ros.offline.replay_node import output_topic
    from motpose_ros.runtime.messages import detections_from_msg
    from motpose_ros.runtime.overlay import caption, draw_detections
    from motpose_ros.runtime.pipeline import K_for_size

    name = result_bag.name.removesuffix("_result")
    with BagReader(result_bag) as bag:
        inp = scan_bag(bag, None, None)
        topic = output_topic("detections")
        detections = {m.timestamp: bag.deserialize(m) for m in bag.messages([topic])} \
            if topic in bag.topics else {}
        for frame in iter_frames(bag, inp, []):
            K, size = image_camera(frame.camera_info[1] if frame.camera_info else None, fallback)
            K = K_for_size(K, size, (frame.rgb.shape[1], frame.rgb.shape[0]))
            msg = detections.get(frame.timestamp)
            dets = detections_from_msg(msg, catalog) if msg is not None else []
            image = draw_detections(frame.rgb, dets, K, catalog)
            yield caption(image, f"{name}  frame {frame.index}  {len(dets)} objects")


def write_video(result_bag: Path, stem: Path, catalog: ObjectCatalog, fallback: Camera,
                keep: set[int]) -> tuple[Path, dict[int, np.ndarray]]:
    """Overlay video of a result bag at `stem` (.mp4 or .avi); also returns the frames listed in `keep`."""
    from motpose_ros.offline.bag.reader import BagReader
    from motpose_ros.offline.replay_node import output_topic

    with BagReader(result_bag) as bag:
        custom = dict(bag.custom_data)
        stamps = [m.timestamp for m in bag.messages([output_topic("detections")])]
    fps = bag_fps(custom, stamps)
    writer, path, size = None, stem, (0, 0)
    kept: dict[int, np.ndarray] = {}
    try:
        for index, image in enumerate(overlay_frames(result_bag, catalog, fallback)):
            if writer is None:
                size = (int(image.shape[1]), int(image.shape[0]))
                writer, path = open_video(stem, fps, size)
            if (image.shape[1], image.shape[0]) != size:
                image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            if index in keep:
                kept[index] = image
    finally:
        if writer is not None:
            writer.release()
    if writer is None:
        raise DemoError(f"{result_bag}: no images to draw")
    return path, kept


# ---- contact sheet ---------------------------------------------------------------------------------------


def pick_frames(counts: list[int], count: int) -> list[tuple[int, int]]:
    """(bag index, frame index) of `count` frames spread evenly over all bags' frames, in order."""
    flat = [(b, i) for b, n in enumerate(counts) for i in range(n)]
    if not flat:
        return []
    picks = np.unique(np.linspace(0, len(flat) - 1, min(count, len(flat))).round().astype(int))
    return [flat[k] for k in picks]


def contact_sheet(tiles: list[np.ndarray], columns: int = SHEET_COLUMNS) -> np.ndarray:
    """(rows * H, columns * W, 3) RGB grid of the tiles at the first tile's size (W, H); empty cells black."""
    h, w = tiles[0].shape[:2]
    columns = min(columns, len(tiles))
    rows = -(-len(tiles) // columns)
    sheet = np.zeros((rows * h, columns * w, 3), dtype=np.uint8)
    for k, image in enumerate(tiles):
        if image.shape[:2] != (h, w):
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        r, c = divmod(k, columns)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = image
    return sheet


def write_png(path: Path, image_rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)):
        raise DemoError(f"{path}: cannot write the PNG")


# ---- the demo ------------------------------------------------------------------------------------------


def run_demo(bags: list[Path], checkpoint: Path, out: Path, through_node: bool, score_threshold: float,
             device: str, sheet_frames: int, progress: bool, informed: bool = False,
             domain_id: int | None = None, precision: str = "auto") -> dict[str, Path]:
    """Replay every bag, then draw the results; returns what was written (name -> path). Through the
    node on `domain_id` (`motpose_ros.offline.replay.replay`: None = the environment's ROS_DOMAIN_ID)."""
    from motpose_core.checkpoint import read_checkpoint
    from motpose_core.eval.report import format_report
    from motpose_ros.offline.replay import ReplaySettings, replay
    from motpose_ros.runtime.pipeline import fallback_camera

    catalog = load_catalog()
    _, cfg, extra = read_checkpoint(checkpoint)
    fallback = fallback_camera(cfg, extra)
    out.mkdir(parents=True, exist_ok=True)
    mode = "through the node" if through_node else "direct"
    written: dict[str, Path] = {}
    results = []
    for bag in bags:
        name = Path(bag).stem if Path(bag).is_file() else Path(bag).name
        known = bag_known_objects(Path(bag), catalog) if informed else ()
        if known:
            print(f"{name}: informed detection, known_objects {list(known)}")
        settings = ReplaySettings(checkpoint, device=device, score_threshold=score_threshold,
                                  known_objects=known, precision=precision)
        res = replay(bag, settings, out=out / f"{name}_result", through_node=through_node, overwrite=True,
                     progress=progress, domain_id=domain_id, log=lambda text: print(text, file=sys.stderr))
        print(f"{name}: {res.frames} frames replayed {mode} ({res.skipped} skipped), {res.detections} "
              f"detections, {res.fps:.2f} frames/s")
        if res.metrics is not None:
            print(format_report(res.metrics))
        written.update({f"{name}_bag": res.out, f"{name}_csv": res.csv})
        results.append((name, res))
    picks = pick_frames([res.frames for _, res in results], sheet_frames)
    tiles: list[np.ndarray] = []
    for b, (name, res) in enumerate(results):
        keep = {i for pb, i in picks if pb == b}
        video, kept = write_video(res.out, out / name, catalog, fallback, keep)
        tiles += [kept[i] for i in sorted(kept)]
        print(f"{name}: overlay video {video}")
        written[f"{name}_video"] = video
    sheet = out / "contact_sheet.png"
    write_png(sheet, contact_sheet(tiles))
    print(f"contact sheet: {sheet}")
    written["contact_sheet"] = sheet
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from motpose_ros.runtime.params import PRECISIONS

    parser.add_argument("--checkpoint", type=Path, default=None, metavar="FILE",
                        help="MOTPose checkpoint (default: the shipped models/motpose_lite.pt)")
    parser.add_argument("--bags", type=Path, nargs="+", default=None, metavar="DIR",
                        help="rosbag2 bags to replay (default: every bag under bags/)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                        help=f"output folder (default {DEFAULT_OUT})")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--through-node", dest="through_node", action="store_true", default=True,
                      help="run the real motpose_node as a subprocess (default)")
    mode.add_argument("--direct", dest="through_node", action="store_false",
                      help="run the node's processing in this process (same outputs, no DDS)")
    parser.add_argument("--score-threshold", type=float, default=0.5)
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS,
                        help="compute precision (auto: bf16 where the CPU / GPU has bf16 units, else fp32)")
    parser.add_argument("--informed", action="store_true",
                        help="informed detection: pass each bag's object list (from its ground truth) "
                             "to the node as known_objects, as in the paper's bin-picking scenario")
    parser.add_argument("--sheet-frames", type=int, default=8, metavar="N",
                        help="frames in the contact sheet (default 8)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--private-domain", action="store_true",
                        help="run the node on a private, localhost-only DDS domain (default: ROS_DOMAIN_ID)")


def run(args: argparse.Namespace) -> int:
    from motpose_core.checkpoint import CheckpointError
    from motpose_ros.offline.bag.reader import BagError
    from motpose_ros.offline.bag.writer import OutputExistsError
    from motpose_ros.offline.replay_node import PRIVATE_DOMAIN, ReplayError
    from motpose_ros.runtime.params import ParamError

    try:
        if args.sheet_frames < 1:
            raise DemoError(f"--sheet-frames must be at least 1, got {args.sheet_frames}")
        checkpoint = resolve_checkpoint(args.checkpoint)
        bags = args.bags if args.bags else sample_bags()
        if not bags:
            raise DemoError(f"no bags given and no sample bags under {SAMPLE_BAGS}")
        run_demo(bags, checkpoint, args.out, args.through_node, args.score_threshold, args.device,
                 args.sheet_frames, not args.no_progress, args.informed,
                 PRIVATE_DOMAIN if args.private_domain else None, args.precision)
    except (DemoError, BagError, ReplayError, CheckpointError, ParamError, CatalogError,
            OutputExistsError) as exc:
        print(f"motpose demo: error: {exc}", file=sys.stderr)
        return 1
    return 0
