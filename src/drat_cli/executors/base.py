"""What every executor shares: the job a sweep hands over, its outcome, the Protocol, and
`execute`, the function that runs one job wherever the executor puts it.

A job carries no decision about its run directory: `execute` looks at the directory when
the run starts (on the worker, in the SLURM job, in the driver for the local pool) and
picks finished / resume / fresh there (`drat_cli.sweep_run.run_state`), so that a job that an
engine retries or requeues continues from the run's latest checkpoint.

Nothing here imports ray or submitit; this module is imported on every sweep.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Protocol

from drat_cli.run_env import FAULT_ENV, NO_PLOTS_ENV
from drat_cli.sweep_run import RunSpec, command, run_state

# environment variables of the driver that a run gets wherever it runs (a Ray worker or a
# SLURM job does not inherit the driver's environment at the time of the sweep)
FORWARDED_ENV = (FAULT_ENV, NO_PLOTS_ENV)
# exit codes of a trainer that was killed rather than one that refused or failed: a signal
# (Popen reports -N), or 128 + SIGKILL / SIGTERM from a shell or os._exit(137)
KILLED_EXITS = (128 + signal.SIGKILL, 128 + signal.SIGTERM)


@dataclass(frozen=True)
class RunJob:
    """One run of the grid, as plain data (it is pickled to Ray workers and SLURM jobs)."""

    env: str
    method: str
    seed: int
    path: str  # the run directory
    preset: str | None
    overrides: tuple[str, ...]
    threads: int  # torch threads (run.threads of a fresh run; Ray's num_cpus)
    total: int  # run.iterations: what "finished" means
    attempt: int = 0  # 0, then 1, 2, ... for the sweep's retries of a killed run
    environ: tuple[tuple[str, str], ...] = ()  # FORWARDED_ENV's values in the driver

    @property
    def label(self) -> str:
        return f"{self.env} · {self.method} · seed {self.seed}"

    @property
    def log(self) -> Path:
        p = Path(self.path)
        return p.parent / f"{p.name}.log"

    def retry(self) -> RunJob:
        return replace(self, attempt=self.attempt + 1)


@dataclass(frozen=True)
class Outcome:
    """How a job ended: the trainer's exit code, or (returncode None) why the engine could
    not give one (a Ray task lost beyond its retries, a SLURM job that failed to start)."""

    returncode: int | None
    error: str | None = None
    skipped: bool = False  # the run was already finished when the job started

    @property
    def ok(self) -> bool:
        return self.returncode == 0

    @property
    def killed(self) -> bool:
        """The trainer was killed (out of memory, preempted, its machine lost): resuming it
        from its checkpoint is worth a retry. Refusals (2), NaN (3) and crashes (1) are not
        retried: they would repeat."""
        rc = self.returncode
        return rc is not None and (rc < 0 or rc in KILLED_EXITS)

    def describe(self) -> str:
        if self.returncode is not None:
            return f"exit {self.returncode}"
        return self.error or "no exit code"


class Executor(Protocol):
    """Where a sweep's runs execute. The driver (drat_cli.sweep) keeps at most --jobs jobs
    submitted, polls `wait_any`, and cancels what is left when it is interrupted."""

    name: str

    def start(self, sweep_dir: Path) -> None:
        """Connect (start an engine, join a cluster) and check what the runs need, before
        any job is submitted; a problem is a ConfigError (exit 2)."""

    def submit(self, job: RunJob) -> None:
        """Start `job` (or queue it with the engine)."""

    def wait_any(self, timeout: float) -> list[tuple[RunJob, Outcome]]:
        """Jobs that ended since the last call, waiting up to `timeout` seconds for one."""

    def cancel(self, job: RunJob) -> None:
        """Stop a submitted job (its trainer is killed; the run resumes on the next sweep)."""

    def close(self) -> None:
        """Release the engine (a Ray instance this executor started is shut down)."""


def job_command(job: RunJob) -> tuple[str, list[str]]:
    """The run's state, decided from its directory now, and the `drat train` command for
    it (the same command the local pool has always run)."""
    spec = RunSpec(job.env, job.method, job.seed, Path(job.path))
    state = run_state(spec, job.total)
    return state, command(spec, state, job.preset, list(job.overrides), job.threads)


def open_log(job: RunJob):
    """The run's log beside its directory, always appended to: a retry's lines and a later
    sweep's lines follow the earlier ones under a header, so no earlier log is lost."""
    job.log.parent.mkdir(parents=True, exist_ok=True)
    earlier = job.log.is_file() and job.log.stat().st_size > 0
    fh = open(job.log, "a")  # noqa: SIM115
    if job.attempt:
        fh.write(f"\n--- drat sweep: attempt {job.attempt + 1} (resuming the run) ---\n")
    elif earlier:
        stamp = datetime.now().strftime("%Y-%m-%d %H:%M:%S")
        fh.write(f"\n--- drat sweep: started again at {stamp} ---\n")
    fh.flush()
    return fh


def die_with_parent():
    """Linux: a function for Popen's preexec_fn that has the trainer killed when the process
    that started it dies (a sweep driver killed, a Ray worker killed by ray.cancel or a lost
    node, a cancelled submitit job), so that no orphan keeps the run directory's lock and a
    retry can resume it. libc is looked up here, before the fork, so the child only makes
    the call."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    pr_set_pdeathsig = 1

    def set_pdeathsig() -> None:  # pragma: no cover - runs in the child before exec
        prctl(pr_set_pdeathsig, int(signal.SIGKILL))

    return set_pdeathsig


def execute(job: RunJob) -> Outcome:
    """Run one job to its end in a `drat train` process and return its exit code (called on
    a Ray worker or in a submitit job; never raises for a failed run)."""
    state, cmd = job_command(job)
    if state == "finished":
        return Outcome(0, skipped=True)
    env = {**os.environ, **dict(job.environ)}
    with open_log(job) as log:
        proc = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            preexec_fn=die_with_parent(),
        )
        try:
            return Outcome(proc.wait())
        except BaseException:
            proc.kill()
            proc.wait()
            raise


def log_tail(path: Path, lines: int = 8) -> list[str]:
    """The last non-empty lines of a run's log (shown when the run fails)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 16384))
            text = fh.read().decode("utf-8", errors="replace")
    except OSError:
        return []
    return [line.rstrip() for line in text.splitlines() if line.strip()][-lines:]


def forwarded_environ() -> tuple[tuple[str, str], ...]:
    return tuple((k, os.environ[k]) for k in FORWARDED_ENV if k in os.environ)
