"""`drat sweep`: a grid of runs (env × method × seed) as separate processes, J at a time.

Layout: SWEEP_DIR/sweep.json (the grid) and SWEEP_DIR/ENV/METHOD/seedK/ (one run directory
each). Running the same sweep again skips finished runs and hands every other run that has
a config.yaml to `drat train --resume`, which continues it from its latest checkpoint or,
when it died before its first checkpoint, starts it again in place; no run directory is
ever deleted. Running it again with more seeds (`--seeds 3-5`) extends the grid.

The sweep holds a lock on SWEEP_DIR while it runs, and every trainer one on its run
directory (drat_cli.runlock), so two sweeps (or a sweep and a lone `drat train`) never
write one run at the same time.

Where the runs execute is an executor (drat_cli.executors: the local pool, Ray tasks,
SLURM jobs through submitit; docs/scaling.md). The driver here only submits RunJobs,
waits for any, retries killed runs and draws the display; whether a run is finished, to be
resumed or new is decided where it starts (`drat_cli.sweep_run.run_state`, called by the
job itself).
"""

from __future__ import annotations

import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)

from drat_cli.config import ConfigError
from drat_cli.executors import ExecutorOptions, Outcome, RunJob, log_tail
from drat_cli.runlock import DirectoryLock
from drat_cli.sweep_run import RunSpec, iterations_done, run_state

SPEC_FILE = "sweep.json"


def parse_seeds(text: str | int) -> list[int]:
    """`--seeds`: N means seeds 0..N-1; otherwise a comma list of seeds and ranges A-B
    (both ends included), e.g. `3-5` or `0,2,7` or `0,4-6`."""
    text = str(text).strip()
    if re.fullmatch(r"\d+", text):
        n = int(text)
        if n < 1:
            raise ConfigError(
                f"--seeds {text}: a bare number is a count of seeds (0..N-1) and must be at "
                "least 1; for seed 0 alone write --seeds 0-0."
            )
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


@dataclass
class Engine:
    """Where and how the runs of a sweep execute (`drat sweep --executor ...`)."""

    name: str = "local"  # drat_cli.executors.EXECUTORS
    options: ExecutorOptions = field(default_factory=ExecutorOptions)
    retries: int | None = None  # retries of a killed run [local 0, ray and submitit 2]
    threads: int | None = None  # torch threads per run [local: cores // jobs; others 1]

    def retry_count(self) -> int:
        return self.retries if self.retries is not None else (0 if self.name == "local" else 2)

    def torch_threads(self, jobs: int) -> int:
        if self.threads is not None:
            return self.threads
        return max(1, (os.cpu_count() or 2) // jobs) if self.name == "local" else 1


def run_sweep(
    sweep_dir: Path,
    envs: list[str],
    methods: list[str],
    seeds: int | list[int],
    preset: str | None,
    jobs: int | None,
    overrides: list[str],
    console: Console,
    engine: Engine | None = None,
) -> int:
    """Run the grid (`seeds`: a list, or N for 0..N-1); returns the number of failed runs.
    `jobs`: runs submitted at a time [1 for the local pool; every pending run otherwise]."""
    from drat_cli.compose import compose
    from drat_cli.executors import EXECUTORS
    from drat_cli.methods import resolve_run_plugins

    engine = engine or Engine()
    seeds = seed_list(seeds)
    if engine.name not in EXECUTORS:
        raise ConfigError(
            f"unknown executor {engine.name!r}; choose one of {', '.join(EXECUTORS)}."
        )
    if (jobs is not None and jobs < 1) or not seeds:
        raise ConfigError(f"--jobs and --seeds must be at least 1 (got {jobs} and {seeds}).")
    for what, value in (("--threads", engine.threads), ("--retries", engine.retries)):
        if value is not None and value < (1 if what == "--threads" else 0):
            raise ConfigError(f"{what} must be at least {1 if what == '--threads' else 0}.")
    totals = {}
    for env in envs:  # fail fast on bad names or overrides, before any process starts
        for method in methods:
            base, rel, tgt, label = resolve_run_plugins(env, None, None, None, method)
            cfg = compose(env, base, rel, tgt, preset=preset, overrides=overrides, method=label)
            totals[(env, method)] = int(cfg.run.iterations)
    if sweep_dir.exists() and not sweep_dir.is_dir():
        raise ConfigError(f"--sweep-dir {str(sweep_dir)!r} is a file, not a directory.")
    try:
        sweep_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(
            f"cannot create the sweep directory {str(sweep_dir)!r} ({exc.strerror or exc})."
        ) from None
    if engine.name != "local":  # other machines see the runs by their absolute paths
        sweep_dir = sweep_dir.resolve()
    with DirectoryLock(sweep_dir, "sweep directory"):
        return _run_locked(
            sweep_dir, envs, methods, seeds, preset, jobs, overrides, totals, console, engine
        )


def _run_locked(
    sweep_dir, envs, methods, seeds, preset, jobs, overrides, totals, console, engine
) -> int:
    from drat_cli.executors import RunJob, make_executor
    from drat_cli.executors.base import forwarded_environ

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
    # a first look, for the display only: each run decides for itself when it starts
    pending = [s for s in specs if run_state(s, totals[(s.env, s.method)]) != "finished"]
    if jobs is None:
        jobs = 1 if engine.name == "local" else max(1, len(pending))
    threads = engine.torch_threads(jobs)
    environ = forwarded_environ()
    queue = [
        RunJob(
            s.env,
            s.method,
            s.seed,
            str(s.path),
            preset,
            tuple(overrides),
            threads,
            totals[(s.env, s.method)],
            environ=environ,
        )
        for s in pending
    ]
    failed: list[RunJob] = []
    if not queue:
        console.print(f"sweep {sweep_dir}: {len(specs)}/{len(specs)} runs finished")
        return 0
    retries = engine.retry_count()
    executor = make_executor(
        engine.name, engine.options, retries, local_cpus=min(jobs, len(queue)) * threads
    )
    display = SweepDisplay(console, specs, totals, len(specs) - len(pending))
    try:
        executor.start(sweep_dir)
        with display:
            running: set[RunJob] = set()
            while queue or running:
                while queue and len(running) < jobs:
                    job = queue.pop(0)
                    executor.submit(job)
                    running.add(job)
                for job, outcome in executor.wait_any(0.5):
                    running.discard(job)
                    if not outcome.ok and outcome.killed and job.attempt < retries:
                        display.retrying(job, outcome, retries)
                        queue.insert(0, job.retry())
                        continue
                    display.ended(job, outcome)
                    if not outcome.ok:
                        failed.append(job)
                display.refresh(running, queued=len(queue), failed=len(failed))
    finally:
        executor.close()  # cancels whatever still runs (an interrupted sweep)
    done = len(specs) - len(failed)
    console.print(f"sweep {sweep_dir}: {done}/{len(specs)} runs finished")
    return len(failed)


class SweepDisplay:
    """The sweep's live display, the same for every executor: an overall bar (runs done,
    running, queued, failed, ETA) and a bar per started run, read from the run directories
    (progress.csv), which the driver sees for every executor. A run counts as started once
    its log exists; a failed run is reported with the tail of its log."""

    def __init__(self, console: Console, specs, totals, done: int) -> None:
        self.console = console
        self.totals = totals
        self.iter_total = sum(totals[(s.env, s.method)] for s in specs)
        # iterations already on disk: the ETA counts only what this sweep does
        self.iter_start = sum(
            min(iterations_done(s.path), totals[(s.env, s.method)]) for s in specs
        )
        self.iter_ended = 0  # iterations of runs that ended in this sweep, beyond iter_start
        self.t0 = time.monotonic()
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.fields[eta]}"),
            console=console,
        )
        self.overall = self.progress.add_task(
            "[bold]sweep", total=len(specs), completed=done, eta=""
        )
        self.bars: dict[RunJob, TaskID] = {}
        self.started: dict[RunJob, int] = {}  # iterations a run had when its job started

    def __enter__(self) -> SweepDisplay:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.progress.__exit__(*exc)

    def refresh(self, running, queued: int, failed: int) -> None:
        live = 0
        for job in running:
            if job not in self.bars:
                if not job.log.exists():  # queued with the engine, not started yet
                    continue
                self.bars[job] = self.progress.add_task(job.label, total=job.total, eta="")
            n = iterations_done(Path(job.path))
            self.started.setdefault(job, n)
            live += max(0, n - self.started[job])
            self.progress.update(self.bars[job], completed=n)
        parts = [f"running {len(self.bars)}"]
        if queued or len(running) > len(self.bars):
            parts.append(f"queued {queued + len(running) - len(self.bars)}")
        if failed:
            parts.append(f"[red]failed {failed}[/]")
        self.progress.update(
            self.overall,
            description="[bold]sweep[/] · " + " · ".join(parts),
            eta=self.eta(live),
        )

    def eta(self, live: int) -> str:
        done = self.iter_ended + live
        elapsed = time.monotonic() - self.t0
        left = self.iter_total - self.iter_start - done
        if done <= 0 or elapsed <= 0 or left <= 0:
            return ""
        return f"ETA {format_seconds(left * elapsed / done)}"

    def _end_bar(self, job: RunJob) -> None:
        n = iterations_done(Path(job.path))
        self.iter_ended += max(0, n - self.started.pop(job, n))
        task = self.bars.pop(job, None)
        if task is not None:
            self.progress.remove_task(task)

    def retrying(self, job: RunJob, outcome: Outcome, retries: int) -> None:
        self._end_bar(job)
        self.console.print(
            f"[yellow]retrying[/] {job.label} (killed, {outcome.describe()}; attempt "
            f"{job.attempt + 2} of {retries + 1}): it resumes from its latest checkpoint"
        )

    def ended(self, job: RunJob, outcome: Outcome) -> None:
        self._end_bar(job)
        self.progress.advance(self.overall)
        if outcome.ok:
            return
        self.console.print(f"[red]failed[/] {job.label} ({outcome.describe()}); see {job.log}")
        for line in log_tail(job.log):
            self.console.print(f"  [dim]│[/] {escape(line)}", highlight=False)


def format_seconds(s: float) -> str:
    s = int(round(s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"
