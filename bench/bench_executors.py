"""What an engine costs a sweep: one 4-run grid through `--executor ray` and through the
local pool at the same concurrency, and the same runs one after another.

    .venv/bin/python bench/bench_executors.py [--quick] [--iterations N] [--out FILE]

The grid is point-robot × {pearl, air} × seeds {0, 1} with 1 torch thread per run
(`--threads 1`); `--quick` uses the smoke preset (2 iterations a run, for checking that the
script works), otherwise the quick preset (20 iterations a run, about 70 minutes for the
three modes; `--iterations 6` keeps the grid and takes about 20). Each mode is a fresh
`drat sweep` process in a fresh sweep directory, timed from its start to its exit, so
Ray's wall time includes starting (and stopping) its local instance. Modes:

- `sequential`: `--executor local --jobs 1`;
- `local`: `--executor local --jobs J` (J = min(4, cores));
- `ray`: `--executor ray --jobs J`, on a local Ray instance of J CPUs.

The targets (docs/benchmarks.md, "Sweep engines"): ray ≤ 1.15 × local, and both ≥ 1.6 ×
faster than sequential, on a 2-core machine with nothing else running. The script also
checks that the three modes wrote the same numbers (progress.csv without its timing
columns).

Each mode is then run a second time on its finished sweep directory (`rerun_finished_s`):
what resuming a finished sweep costs. The driver finds every run finished before it starts
an engine, so no Ray instance is started then.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ENV = "point-robot"
METHODS = ("pearl", "air")
SEEDS = 2
TARGET_RAY_OVER_LOCAL = 1.15
TARGET_SPEEDUP = 1.6


def numbers(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "progress.csv").open(newline="") as fh:
        return [
            {k: v for k, v in r.items() if not k.startswith("time/")} for r in csv.DictReader(fh)
        ]


def sweep(root: Path, mode: str, executor: str, jobs: int, preset: str, iterations: int) -> float:
    cmd = [sys.executable, "-m", "drat_cli", "sweep", "--env", ENV]
    for m in METHODS:
        cmd += ["--method", m]
    cmd += ["--seeds", str(SEEDS), "--preset", preset, "--threads", "1", "--jobs", str(jobs)]
    cmd += ["--executor", executor, "--sweep-dir", str(root / mode)]
    if iterations:
        cmd.append(f"run.iterations={iterations}")
    env = {k: v for k, v in os.environ.items() if k not in ("DRAT_FAULT", "RAY_ADDRESS")}
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(f"{mode}: drat sweep failed ({out.returncode}):\n{out.stdout}{out.stderr}")
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke preset: checks the script")
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "executors.json"
    )
    parser.add_argument(
        "--iterations",
        type=int,
        default=0,
        help="iterations a run (0: the preset's); fewer make the whole script shorter and "
        "weigh the engine's start-up more",
    )
    args = parser.parse_args()
    preset = "smoke" if args.quick else "quick"
    cores = os.cpu_count() or 2
    jobs = min(SEEDS * len(METHODS), cores)
    have_ray = importlib.util.find_spec("ray") is not None
    load_before = os.getloadavg()
    walls: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="drat-bench-executors-") as tmp:
        root = Path(tmp)
        modes = [("local", "local", jobs), ("sequential", "local", 1)]
        if have_ray:
            modes.insert(1, ("ray", "ray", jobs))
        rerun: dict[str, float] = {}
        for mode, executor, j in modes:
            walls[mode] = sweep(root, mode, executor, j, preset, args.iterations)
            rerun[mode] = sweep(root, mode, executor, j, preset, args.iterations)
            print(
                f"{mode:>10}: {walls[mode]:7.1f} s (rerun when finished {rerun[mode]:.1f} s)",
                flush=True,
            )
        runs = [f"{ENV}/{m}/seed{s}" for m in METHODS for s in range(SEEDS)]
        same = all(
            numbers(root / mode / run) == numbers(root / "sequential" / run)
            for mode in walls
            for run in runs
        )
    result: dict = {
        "grid": {
            "env": ENV,
            "methods": list(METHODS),
            "seeds": SEEDS,
            "preset": preset,
            "iterations": args.iterations or "the preset's",
        },
        "quick": args.quick,
        "cores": cores,
        "jobs": jobs,
        "threads_per_run": 1,
        "load_average_before": [round(x, 2) for x in load_before],
        "wall_s": walls,
        "rerun_finished_s": rerun,
        "same_numbers_in_every_mode": same,
        "targets": {
            "ray_over_local_at_most": TARGET_RAY_OVER_LOCAL,
            "speedup_over_sequential_at_least": TARGET_SPEEDUP,
        },
    }
    result["local_speedup_over_sequential"] = walls["sequential"] / walls["local"]
    checks = {"local_speedup": result["local_speedup_over_sequential"] >= TARGET_SPEEDUP}
    if have_ray:
        result["ray_over_local"] = walls["ray"] / walls["local"]
        result["ray_speedup_over_sequential"] = walls["sequential"] / walls["ray"]
        checks["ray_overhead"] = result["ray_over_local"] <= TARGET_RAY_OVER_LOCAL
        checks["ray_speedup"] = result["ray_speedup_over_sequential"] >= TARGET_SPEEDUP
    else:
        result["ray"] = "not installed (pip install 'drat-cli[ray]'): not measured"
    result["meets_targets"] = checks
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "grid"}, indent=2))
    if not same:
        raise SystemExit("the modes wrote different numbers")


if __name__ == "__main__":
    main()
