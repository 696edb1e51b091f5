"""bf16 against fp32 training from the same seed: are the loss curves within seed-to-seed noise?

Reads the per-step records (`log_every: 1`) of `motpose train` runs of one config, each fp32 or
bf16 at some seed (from its train_config.json). A seed with both an fp32 and a bf16 run is a pair;
the fp32 runs of the other seeds are its noise reference (another initialisation and batch order).
Per pair, loss term and window of steps (default 100): each run's mean over the window, the
difference bf16 - fp32 and each other seed's fp32 difference from the pair's fp32. A term is within
noise in a window when |bf16 - fp32| <= max(max over the other seeds |fp32_other - fp32|,
FLOOR * |fp32|), and within noise overall when it is in every window of every pair. Writes the JSON
summary given by --out.

    .venv/bin/python tools/research/precision_train_ab.py runs/precision_ab_* \
        --out benchmarks/precision_train_ab.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

FLOOR = 0.01  # relative: differences under 1 % of the fp32 value count as within noise
Losses = dict[int, dict[str, float]]  # {step: {loss term: value}}


def sig(value: float) -> float:
    """`value` to 6 significant digits (the small terms are 1e-4)."""
    return float(f"{value:.6g}")


def step_losses(run: Path) -> Losses:
    """The loss terms of each step record in `run`/metrics.jsonl."""
    from motpose_core.train.curves import read_metrics

    records = read_metrics(run / "metrics.jsonl")
    return {r["step"]: {k: v for k, v in r.items() if k.startswith("loss")}
            for r in records if r.get("type") == "step"}


def run_key(run: Path) -> tuple[str, int]:
    """(precision, seed) a run trained with, from its train_config.json."""
    cfg = json.loads((run / "train_config.json").read_text())
    return cfg["optim"]["precision"], cfg["seed"]


def index_runs(runs: list[Path]) -> dict[tuple[str, int], Path]:
    """The runs keyed (precision, seed): fp32 / bf16 only, one run per key, a pair and two fp32 seeds."""
    keyed: dict[tuple[str, int], Path] = {}
    for run in runs:
        key = run_key(run)
        if key[0] not in ("fp32", "bf16") or key in keyed:
            raise SystemExit(f"{run}: (precision, seed) {key} is not fp32 / bf16 or repeats {keyed.get(key)}")
        keyed[key] = run
    fp32 = {s for p, s in keyed if p == "fp32"}
    if not any(p == "bf16" and s in fp32 for p, s in keyed) or len(fp32) < 2:
        raise SystemExit(f"need fp32 and bf16 runs of one seed and fp32 runs of another; got {sorted(keyed)}")
    return keyed


def window_row(fp32: float, bf16: float, others: dict[int, float]) -> dict:
    """One window of one pair: the means, the differences from its fp32 run and the verdict."""
    seed_diffs = {f"seed{s}": v - fp32 for s, v in others.items()}
    band = max(max(abs(d) for d in seed_diffs.values()), FLOOR * abs(fp32))
    return {"fp32": sig(fp32), "bf16": sig(bf16), "bf16_minus_fp32": sig(bf16 - fp32),
            "other_seeds_fp32_minus_fp32": {k: sig(d) for k, d in seed_diffs.items()},
            "noise_band": sig(band), "within_noise": abs(bf16 - fp32) <= band}


def compare_pair(seed: int, losses: dict[tuple[str, int], Losses], window: int) -> dict[str, dict]:
    """Per loss term: the windows of the pair at `seed` against the fp32 runs of the other seeds."""
    steps = sorted(losses[("fp32", seed)])
    if any(sorted(r) != steps for r in losses.values()):
        raise SystemExit(f"the runs logged different steps ({[len(r) for r in losses.values()]}): "
                         "train them with the same config and log_every: 1")
    others = [s for p, s in losses if p == "fp32" and s != seed]
    mean = lambda key, term, chunk: statistics.fmean(losses[key][s][term] for s in chunk)  # noqa: E731
    terms = {}
    for term in losses[("fp32", seed)][steps[0]]:
        rows = [{"steps": [chunk[0], chunk[-1]],
                 **window_row(mean(("fp32", seed), term, chunk), mean(("bf16", seed), term, chunk),
                              {s: mean(("fp32", s), term, chunk) for s in others})}
                for chunk in (steps[i:i + window] for i in range(0, len(steps), window))]
        terms[term] = {"within_noise": all(r["within_noise"] for r in rows),
                       "windows_within_noise": f"{sum(r['within_noise'] for r in rows)}/{len(rows)}",
                       "windows": rows}
    return terms


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="run folders (fp32 / bf16 at some seeds)")
    parser.add_argument("--window", type=int, default=100, help="steps per averaged window")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "precision_train_ab.json")
    args = parser.parse_args(argv)
    import torch

    from motpose_core.precision import cpu_has_bf16
    from motpose_ros.offline.bench import cpu_model

    keyed = index_runs(args.runs)
    losses = {key: step_losses(run) for key, run in keyed.items()}
    pairs = {f"seed{s}": compare_pair(s, losses, args.window)
             for p, s in sorted(keyed) if p == "bf16" and ("fp32", s) in keyed}
    terms = next(iter(pairs.values()))
    args_text = " ".join(sys.argv[1:] if argv is None else argv)
    report = {"command": f"python tools/research/precision_train_ab.py {args_text}", "cpu": cpu_model(),
              "cpu_bf16_units": cpu_has_bf16(), "torch": torch.__version__,
              "runs": {f"{p}_seed{s}": str(run) for (p, s), run in sorted(keyed.items())},
              "window_steps": args.window,
              "rule": f"within_noise: |bf16 - fp32| <= noise_band = max(max over the other seeds "
                      f"|fp32_other - fp32|, {FLOOR} * |fp32|) for the window means of a pair (one seed); "
                      "a term is within noise when every window of every pair is",
              "within_noise": {t: all(pair[t]["within_noise"] for pair in pairs.values()) for t in terms},
              "pairs": pairs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    summary = {seed: {t: v["windows_within_noise"] for t, v in pair.items()} for seed, pair in pairs.items()}
    print(json.dumps({"runs": report["runs"], "rule": report["rule"], "windows_within_noise": summary,
                      "within_noise": report["within_noise"]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
