"""The generation loop: one sequence = settle a pile, run the split's gripper action, write frames.

Sequences are independent tasks with seeds derived from (seed, split, index), so the output does not
depend on the number of worker processes; each task opens its own pybullet DIRECT clients. The same
determinism lets an interrupted run resume: a finished sequence is kept, any other one regenerated.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
import tempfile
import time
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
from tqdm import tqdm

from motpose_core.catalog import load_catalog
from motpose_core.synth.config import (
    DEPTH_SCALE,
    GRIPPER_OBJ_ID,
    SPLITS,
    STEPS_PER_FRAME,
    GeneratorConfig,
    GeneratorConfigError,
    synpick_sequence_count,
)
from motpose_core.synth.gripper import GRIPPER_SHAPE, Gripper, make_action
from motpose_core.synth.mesh_visual import check_mesh_visuals
from motpose_core.synth.render import Camera, Renderer
from motpose_core.synth.scene import PhysicsScene, choose_objects
from motpose_core.synth.writer import GtEntry, SequenceWriter

GRIPPER_KEY = 1_000_000  # label of the gripper in the render (object instance keys count from 0)


@dataclass(frozen=True)
class SequenceResult:
    split: str
    index: int
    path: Path
    frames: int
    seconds: float  # wall clock
    cpu_seconds: float  # CPU time of this process for the sequence
    kept: bool = False  # a finished sequence of an earlier run, kept by `resume`


def sequence_seed(seed: int, split: str, index: int) -> int:
    """The seed of one sequence, independent of the order in which sequences run."""
    entropy = [int(seed), zlib.crc32(split.encode()), int(index)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def sequence_complete(cfg: GeneratorConfig, split: str, index: int, out_root: str | Path) -> bool:
    """Whether `out_root/split/NNNNNN` is a finished sequence of `cfg`.

    Finished: its log.txt (written last) names this sequence's seed and look, and it holds
    `cfg.frames` frames at `cfg.resolution`. Object count, camera and fill options are not checked (a
    scene may hold fewer objects than asked for), so a run that changes them must not resume into an
    older folder.
    """
    path = Path(out_root) / split / f"{index:06d}"
    try:
        first = (path / "log.txt").read_text().split("\n", 1)[0]
        frames = json.loads((path / "scene_gt.json").read_text())
    except (OSError, ValueError):
        return False
    fields = dict(item.split("=", 1) for item in first.split() if "=" in item)
    if fields.get("seed") != str(sequence_seed(cfg.seed, split, index)) or fields.get("look") != cfg.look:
        return False
    if len(frames) != cfg.frames:
        return False
    last = cv2.imread(str(path / "rgb" / f"{cfg.frames - 1:06d}.jpg"))
    return last is not None and (last.shape[1], last.shape[0]) == tuple(cfg.resolution)


def _world_pose(client: int, body: int) -> tuple[np.ndarray, list[float], np.ndarray]:
    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
    R = np.asarray(p.getMatrixFromQuaternion(quat), dtype=np.float64).reshape(3, 3)
    return np.asarray(pos, dtype=np.float64), list(quat), R


def _write_frame(im_id: int, scene: PhysicsScene, gripper: Gripper, renderer: Renderer,
                 writer: SequenceWriter) -> None:
    bodies = [(o.key, o.obj_id, o.body, o.shape) for o in scene.objects]
    bodies.append((GRIPPER_KEY, GRIPPER_OBJ_ID, gripper.body, GRIPPER_SHAPE))  # the gripper is last
    poses = {key: _world_pose(scene.client, body) for key, _, body, _ in bodies}
    renderer.sync({key: (shape, poses[key][0], poses[key][1]) for key, _, _, shape in bodies})
    frame = renderer.render()
    silhouettes = renderer.silhouettes(frame)
    entries = []
    for key, obj_id, _, _ in bodies:
        R, t = renderer.camera.pose_in_camera(poses[key][0], poses[key][2])
        entries.append(GtEntry(key, obj_id, R, t, silhouettes[key]))
    writer.add_frame(im_id, frame, entries)


def generate_sequence(cfg: GeneratorConfig, split: str, index: int, out_root: str | Path) -> SequenceResult:
    """Generate `out_root/split/NNNNNN` (replacing an earlier one); deterministic for (cfg, split, index)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; SynPick splits: {', '.join(SPLITS)}")
    start, cpu_start = time.perf_counter(), time.process_time()
    action = SPLITS[split]
    seed = sequence_seed(cfg.seed, split, index)
    rng = np.random.default_rng(seed)
    path = Path(out_root) / split / f"{index:06d}"
    if path.exists():
        shutil.rmtree(path)
    catalog = load_catalog(models_dir=cfg.models_dir)
    with tempfile.TemporaryDirectory(prefix="motpose_synth_") as cache:
        scene = PhysicsScene(catalog, Path(cache), look=cfg.look)
        renderer = None
        try:
            ids = choose_objects(catalog, rng, cfg.objects, cfg.fill_litres, unique=action != "move")
            lin, ang = scene.build_pile(ids, rng)
            tote = scene.tote
            gripper = Gripper(scene, np.array([-0.18, -0.1, tote.rim_z + 0.3]))
            camera = Camera.above_tote(cfg.resolution[0], cfg.resolution[1], tote, cfg.camera_height_m,
                                       cfg.fov_deg, cfg.camera_tilt_deg)
            light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
            renderer = Renderer(camera, tote, light)
            writer = SequenceWriter(path, camera, DEPTH_SCALE, cfg.jpeg_quality)
            writer.log(0, f"split={split} action={action} seed={seed} look={cfg.look} objects="
                          + ",".join(str(o.obj_id) for o in scene.objects)
                          + f" settled: max speed {lin:.4f} m/s {ang:.4f} rad/s")
            frame_no = [0]
            plan = make_action(action, scene, gripper, rng, lambda text: writer.log(frame_no[0], text))
            for im_id in range(cfg.frames):
                frame_no[0] = im_id
                if im_id > 0:
                    for _ in range(STEPS_PER_FRAME):
                        next(plan)
                        scene.step()
                _write_frame(im_id, scene, gripper, renderer, writer)
            writer.close()
        finally:
            scene.close()
            if renderer is not None:
                renderer.close()
    return SequenceResult(split, index, path, cfg.frames, time.perf_counter() - start,
                          time.process_time() - cpu_start)


def _run_task(task: tuple[GeneratorConfig, str, int, str]) -> SequenceResult:
    return generate_sequence(*task)


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)


def generate(cfg: GeneratorConfig, out: str | Path, splits: Iterable[str] | None = None,
             sequences: int | None = None, workers: int = 1, progress: bool = True,
             resume: bool = False) -> list[SequenceResult]:
    """Generate `sequences` per split (None: SynPick's 240 train / 60 test) into `out/<split>/`.

    With `workers > 1` sequences run in parallel processes; the output is the same for any count.
    With `resume`, finished sequences of the same run (`sequence_complete`) are kept, not regenerated.
    """
    splits = list(SPLITS) if splits is None else list(splits)
    for split in splits:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; SynPick splits: {', '.join(SPLITS)}")
    catalog = load_catalog(models_dir=cfg.models_dir)  # fails here, not in a worker, when invalid
    check_mesh_visuals([o.mesh_path for o in catalog.objects if o.mesh_path is not None])
    picking = any(SPLITS[s] != "move" for s in splits)
    if picking and cfg.objects is not None and cfg.objects > catalog.num_classes:
        raise GeneratorConfigError(f"objects: picking scenes hold unique objects, at most "
                                   f"{catalog.num_classes}, got {cfg.objects}")
    tasks = [(cfg, split, i, str(out)) for split in splits
             for i in range(synpick_sequence_count(split) if sequences is None else sequences)]
    results = []
    if resume:
        finished = [sequence_complete(*task) for task in tasks]
        results = [SequenceResult(split, i, Path(root) / split / f"{i:06d}", cfg.frames, 0.0, 0.0, kept=True)
                   for (_, split, i, root), done in zip(tasks, finished, strict=True) if done]
        tasks = [task for task, done in zip(tasks, finished, strict=True) if not done]
    with tqdm(total=len(tasks) * cfg.frames, unit="frame", desc="generate", disable=not progress) as bar:
        if workers <= 1 or len(tasks) <= 1:
            for task in tasks:
                results.append(_run_task(task))
                bar.update(cfg.frames)
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(workers, len(tasks)), initializer=_worker_init) as pool:
                for result in pool.imap_unordered(_run_task, tasks):
                    results.append(result)
                    bar.update(result.frames)
    return sorted(results, key=lambda r: (splits.index(r.split), r.index))
