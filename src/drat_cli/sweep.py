"""`drat sweep`: a grid of runs (env × method × seed) as separate processes, J at a time.

Layout: SWEEP_DIR/sweep.json (the grid) and SWEEP_DIR/ENV/METHOD/seedK/ (one run directory
each). Running the same sweep again skips finished runs and hands every other run that has
a config.yaml to `drat train --resume`, which continues it from its latest checkpoint or,
when it died before its first checkpoint, starts it again in place; no run directory is
ever deleted. Running it again with more seeds (`--seeds 3-5`) extends the grid.

The sweep holds a lock on SWEEP_DIR while it runs, and every trainer one on its run
directory (drat_cli.runlock), so two sweeps (or a sweep and a lone `drat train`) never
write one run at the same time.
"""

from __future__ import annotations

import json
import os
import re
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
from drat_cli.runlock import DirectoryLock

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


def parse_seeds(text: str | int) -> list[int]:
    """`--seeds`: N means seeds 0..N-1; otherwise a comma list of seeds and ranges A-B
    (both ends included), e.g. `3-5` or `0,2,7` or `0,4-6`."""
    text = str(text).strip()
    if re.fullmatch(r"\d+", text):
        n = int(text)
        if n < 1:
            raise ConfigError(f"--seeds {text}: a number of seeds must be at least 1.")
        return list(range(n))
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)\s*-\s*(\d+)", part)
        if m and int(m.group(1)) <= int(m.group(2)):
            seeds += range(int(m.group(1)), int(m.group(2)) + 1)
        elif re.fullmatch(r"\d+", part) and "," in text:
            seeds.append(int(part))
        else:
            raise ConfigError(
                f"--seeds {text!r} is not a number of seeds (3), a range (3-5), a list (0,2,7) "
                "or a mix of them (0,4-6); seeds are non-negative integers."
            )
    return sorted(set(seeds))


def seed_list(value: int | list[int]) -> list[int]:
    """sweep.json's `seeds`: a list, or (older sweeps) a count N for 0..N-1."""
    return list(range(value)) if isinstance(value, int) else [int(s) for s in value]


def grid(sweep_dir: Path, envs: list[str], methods: list[str], seeds: list[int]) -> list[RunSpec]:
    return [
        RunSpec(e, m, s, sweep_dir / e / m / f"seed{s}")
        for e in envs
        for m in methods
        for s in seeds
    ]


def iterations_done(run_dir: Path) -> int:
    path = run_dir / "progress.csv"
    if not path.is_file():
        return 0
    with path.open() as fh:
        return max(sum(1 for _ in fh) - 1, 0)


def run_state(spec: RunSpec, total: int) -> str:
    """finished | resume (it has a config.yaml: `train --resume` continues or restarts it)
    | fresh (no run yet)"""
    if (spec.path / "checkpoints" / "latest.pt").is_file() and iterations_done(spec.path) >= total:
        return "finished"
    if (spec.path / "config.yaml").is_file():
        return "resume"
    return "fresh"


def read_spec(sweep_dir: Path) -> dict | None:
    path = sweep_dir / SPEC_FILE
    if not path.is_file():
        return None
    try:
        old = json.loads(path.read_text())
        if not isinstance(old, dict):
            raise ValueError("not an object")
        seed_list(old.get("seeds", []))
    except (ValueError, TypeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{str(path)!r} is not a drat sweep description ({exc}).") from None
    return old


def write_spec(sweep_dir: Path, spec: dict) -> dict:
    """Record the grid; a later call on the same folder must ask for the same envs, methods,
    preset and overrides, and may add seeds (sweep.json then lists them all)."""
    path = sweep_dir / SPEC_FILE
    old = read_spec(sweep_dir)
    if old is not None:
        fixed = [k for k in spec if k != "seeds"]
        if {k: old.get(k) for k in fixed} != {k: spec[k] for k in fixed}:
            raise ConfigError(
                f"{str(sweep_dir)!r} holds a different sweep ({json.dumps(old)}); use another "
                "--sweep-dir, or repeat that sweep's options to continue it (more --seeds may "
                "be added)."
            )
        seeds = sorted(set(seed_list(old["seeds"])) | set(spec["seeds"]))
        if seeds == seed_list(old["seeds"]):
            return old
        spec = {**old, "seeds": seeds}
    try:
        sweep_dir.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(spec, indent=2) + "\n")
    except OSError as exc:
        raise ConfigError(
            f"cannot write the sweep directory {str(sweep_dir)!r} "
            f"({exc.strerror or exc}: {exc.filename or path})."
        ) from None
    return spec


def command(
    spec: RunSpec, state: str, preset: str | None, overrides: list[str], threads: int
) -> list[str]:
    # not --quiet: with output to the log file, training prints one line per iteration
    base = [sys.executable, "-m", "drat_cli", "train"]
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
    seeds: int | list[int],
    preset: str | None,
    jobs: int,
    overrides: list[str],
    console: Console,
) -> int:
    """Run the grid (`seeds`: a list, or N for 0..N-1); returns the number of failed runs."""
    from drat_cli.config import compose, resolve_run_plugins

    seeds = seed_list(seeds)
    if jobs < 1 or not seeds:
        raise ConfigError(f"--jobs and --seeds must be at least 1 (got {jobs} and {seeds}).")
    totals = {}
    for env in envs:  # fail fast on bad names or overrides, before any process starts
        for method in methods:
            base, rel, tgt, _ = resolve_run_plugins(env, None, None, None, method)
            cfg = compose(env, base, rel, tgt, preset=preset, overrides=overrides)
            totals[(env, method)] = int(cfg.run.iterations)
    if sweep_dir.exists() and not sweep_dir.is_dir():
        raise ConfigError(f"--sweep-dir {str(sweep_dir)!r} is a file, not a directory.")
    try:
        sweep_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(
            f"cannot create the sweep directory {str(sweep_dir)!r} ({exc.strerror or exc})."
        ) from None
    with DirectoryLock(sweep_dir, "sweep directory"):
        return _run_locked(
            sweep_dir, envs, methods, seeds, preset, jobs, overrides, totals, console
        )


def _run_locked(sweep_dir, envs, methods, seeds, preset, jobs, overrides, totals, console) -> int:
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
