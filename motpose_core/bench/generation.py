"""Generation throughput: frames per second of `motpose generate` for given settings.

`measure(...)` is what `motpose bench` calls; `python -m motpose_core.bench.generation --out FILE` writes
the committed benchmarks/generation.json (640x480 and the lite 320x240, picking and moving).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

from motpose_core.synth.config import DEFAULT_RESOLUTION, LITE_RESOLUTION, GeneratorConfig
from motpose_core.synth.generate import generate


def measure(resolution: tuple[int, int] = DEFAULT_RESOLUTION, frames: int = 60, sequences: int = 2,
            workers: int = 2, objects: int | None = None, seed: int = 0, split: str = "train_pick3") -> dict:
    """Generate `sequences` x `frames` into a temporary folder.

    `frames_per_s`: wall clock, worker start-up and pile settling included. `cpu_ms_per_frame`: CPU
    time the sequences used; `frames_per_s_on_free_cores` = workers / CPU time per frame, what
    `workers` otherwise idle cores give (on a shared machine the wall clock shows the sharing).
    """
    cfg = GeneratorConfig(resolution=tuple(resolution), frames=frames, objects=objects, seed=seed)
    with tempfile.TemporaryDirectory(prefix="motpose_bench_") as out:
        start = time.perf_counter()
        results = generate(cfg, out, [split], sequences, workers, progress=False)
        wall = time.perf_counter() - start
    total = sum(r.frames for r in results)
    cpu_ms = 1000.0 * sum(r.cpu_seconds for r in results) / total
    return {"resolution": f"{resolution[0]}x{resolution[1]}", "split": split, "sequences": sequences,
            "frames_per_sequence": frames, "objects": "~7 litres (SynPick)" if objects is None else objects,
            "workers": workers, "frames": total, "wall_s": round(wall, 2),
            "frames_per_s": round(total / wall, 2),
            "cpu_ms_per_frame": round(cpu_ms, 1),
            "frames_per_s_on_free_cores": round(workers * 1000.0 / cpu_ms, 2),
            "sequence_wall_s": [round(r.seconds, 2) for r in results]}

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/generation.json")
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--sequences", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--note", default="", help="free text stored with the numbers")
    args = parser.parse_args(argv)
    settings = [(DEFAULT_RESOLUTION, "train_pick3"), (DEFAULT_RESOLUTION, "train_move3"),
                (LITE_RESOLUTION, "train_pick3"), (LITE_RESOLUTION, "train_move3")]
    load_before = os.getloadavg()
    runs = [measure(res, args.frames, args.sequences, args.workers, split=split) for res, split in settings]
    load_after = os.getloadavg()
    given = argv if argv is not None else sys.argv[1:]
    report = {"command": shlex.join(["python", "-m", "motpose_core.bench.generation", *given]),
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                          "python": platform.python_version(),
                          "load_average_1min": [round(load_before[0], 2), round(load_after[0], 2)]},
              "note": args.note, "target": ">= 10 frames/s at 640x480 with 2 cores", "runs": runs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    for r in runs:
        print(f"{r['resolution']} {r['split']}: {r['frames_per_s']} frames/s wall, "
              f"{r['cpu_ms_per_frame']} ms CPU per frame ({r['frames']} frames, {r['workers']} workers)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
