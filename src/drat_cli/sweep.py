"""`drat sweep`: a grid of runs (env × method × seed) as separate processes, J at a time.

Layout: SWEEP_DIR/sweep.json (the grid) and SWEEP_DIR/ENV/METHOD/seedK/ (one run directory
each). Running the same sweep again skips finished runs, resumes interrupted ones from their
latest checkpoint and restarts runs that died before their first checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)

from drat_cli.config import ConfigError

SPEC_FILE = "sweep.json"


@dataclass
class RunSpec:
    env: str
    method: str
    seed: int
    path: Path

    @property
    def label(self) -> str:
        return f"{self.env} · {self.method} · seed {self.seed}"


def grid(sweep_dir: Path, envs: list[str], methods: list[str], seeds: int) -> list[RunSpec]:
    return [
        RunSpec(e, m, s, sweep_dir / e / m / f"seed{s}")
        for e in envs
        for m in methods
        for s in range(seeds)
    ]


def iterations_done(run_dir: Path) -> int:
    path = run_dir / "progress.csv"
    if not path.is_file():
        return 0
    with path.open() as fh:
        return max(sum(1 for _ in fh) - 1, 0)


def run_state(spec: RunSpec, total: int) -> str:
    """finished | resume | fresh"""
    if (spec.path / "checkpoints" / "latest.pt").is_file():
        return "finished" if iterations_done(spec.path) >= total else "resume"
    return "fresh"


def write_spec(sweep_dir: Path, spec: dict) -> dict:
    """Record the grid; a later call on the same folder must ask for the same grid."""
    path = sweep_dir / SPEC_FILE
    if path.is_file():
        old = json.loads(path.read_text())
        if {k: old.get(k) for k in spec} != spec:
            raise ConfigError(
                f"{str(sweep_dir)!r} holds a different sweep ({json.dumps(old)}); use another "
                "--sweep-dir, or repeat that sweep's options to continue it."
            )
        return old
    sweep_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(spec, indent=2) + "\n")
    return spec


def command(
    spec: RunSpec, state: str, preset: str | None, overrides: list[str], threads: int
) -> list[str]:
    base = [sys.executable, "-m", "drat_cli", "train", "--quiet"]
    if state == "resume":
        return [*base, "--resume", str(spec.path)]
    cmd = [
        *base,
        "--env",
        spec.env,
        "--method",
        spec.method,
        "--seed",
        str(spec.seed),
        "--run-dir",
        str(spec.path),
    ]
    if preset:
        cmd += ["--preset", preset]
    return [*cmd, f"run.threads={threads}", *overrides]


def run_sweep(
    sweep_dir: Path,
    envs: list[str],
    methods: list[str],
    seeds: int,
    preset: str | None,
    jobs: int,
    overrides: list[str],
    console: Console,
) -> int:
    """Run the grid; returns the number of failed runs."""
    from drat_cli.config import compose, resolve_plugins

    if jobs < 1 or seeds < 1:
        raise ConfigError(f"--jobs and --seeds must be at least 1 (got {jobs} and {seeds}).")
    totals = {}
    for env in envs:  # fail fast on bad names or overrides, before any process starts
        for method in methods:
            rel, tgt, _ = resolve_plugins(env, None, None, method)
            cfg = compose(env, "pearl", rel, tgt, preset=preset, overrides=overrides)
            totals[(env, method)] = int(cfg.run.iterations)
    write_spec(
        sweep_dir,
        {
            "envs": envs,
            "methods": methods,
            "seeds": seeds,
            "preset": preset,
            "overrides": overrides,
        },
    )
    specs = grid(sweep_dir, envs, methods, seeds)
    threads = max(1, (os.cpu_count() or 2) // jobs)
    pending = []
    for spec in specs:
        state = run_state(spec, totals[(spec.env, spec.method)])
        if state == "fresh" and spec.path.exists():
            shutil.rmtree(spec.path)  # died before its first checkpoint: nothing to keep
        if state != "finished":
            pending.append((spec, state))
    failed: list[RunSpec] = []
    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    )
    with progress:
        overall = progress.add_task(
            "[bold]sweep", total=len(specs), completed=len(specs) - len(pending)
        )
        running: list[tuple[RunSpec, subprocess.Popen, TaskID]] = []
        queue = list(pending)
        while queue or running:
            while queue and len(running) < jobs:
                spec, state = queue.pop(0)
                spec.path.parent.mkdir(parents=True, exist_ok=True)
                log = open(spec.path.parent / f"{spec.path.name}.log", "w")  # noqa: SIM115
                proc = subprocess.Popen(
                    command(spec, state, preset, overrides, threads),
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
                task = progress.add_task(spec.label, total=totals[(spec.env, spec.method)])
                running.append((spec, proc, task))
            time.sleep(0.5)
            still = []
            for spec, proc, task in running:
                progress.update(task, completed=iterations_done(spec.path))
                if proc.poll() is None:
                    still.append((spec, proc, task))
                    continue
                progress.remove_task(task)
                progress.advance(overall)
                if proc.returncode != 0:
                    failed.append(spec)
                    console.print(
                        f"[red]failed[/] {spec.label} (exit {proc.returncode}); "
                        f"see {spec.path.parent / (spec.path.name + '.log')}"
                    )
            running = still
    done = len(specs) - len(failed)
    console.print(f"sweep {sweep_dir}: {done}/{len(specs)} runs finished")
    return len(failed)
