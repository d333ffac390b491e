"""`--executor submitit`: each run a SLURM job (through submitit) running the local pool's
`drat train` command; imported only when chosen (the `submitit` extra).

A job that SLURM preempts or that reaches its time limit is requeued by submitit
(`SweepRun` is a `submitit.helpers.Checkpointable`: it resubmits itself with the same
job), and since the job decides the run's state from the run directory when it starts,
the requeued job resumes the run from its latest checkpoint. `--submitit-cluster local`
runs the jobs on this machine through submitit's LocalExecutor (what the tests use).
submitit keeps its job files in SWEEP_DIR/.submitit, which the jobs must see too.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

import submitit

from drat_cli.config import ConfigError
from drat_cli.executors.base import Outcome, RunJob, execute

FOLDER = ".submitit"


class SweepRun(submitit.helpers.Checkpointable):
    """The callable a job runs. On preemption or timeout submitit calls `checkpoint`, whose
    default (Checkpointable's) resubmits this callable with the same RunJob: the run itself
    checkpoints every iteration, so there is nothing else to save."""

    def __call__(self, job: RunJob) -> Outcome:
        return execute(job)


class SubmititExecutor:
    name = "submitit"

    def __init__(
        self,
        cluster: str,
        partition: str | None,
        time_min: int,
        cpus: int | None,
        mem_gb: int | None,
    ) -> None:
        self.cluster = cluster
        self.partition = partition
        self.time_min = time_min
        self.cpus = cpus
        self.mem_gb = mem_gb
        self.executor: Any = None
        self.jobs: dict[RunJob, Any] = {}

    def start(self, sweep_dir: Path) -> None:
        if self.cluster == "slurm" and shutil.which("srun") is None:
            raise ConfigError(
                "--executor submitit submits SLURM jobs, but SLURM's srun is not on PATH "
                "here; run the sweep on a SLURM login node, or give --submitit-cluster local "
                "to run the jobs on this machine through submitit."
            )
        self.executor = submitit.AutoExecutor(folder=str(sweep_dir / FOLDER), cluster=self.cluster)
        self.sweep_dir = sweep_dir

    def parameters(self, job: RunJob) -> dict[str, Any]:
        params: dict[str, Any] = {
            "name": f"drat-{job.env}-{job.method}-s{job.seed}",
            "timeout_min": int(self.time_min),
            "cpus_per_task": int(self.cpus or job.threads),
            "nodes": 1,
            "tasks_per_node": 1,
        }
        if self.mem_gb is not None:
            params["mem_gb"] = self.mem_gb
        if self.partition:
            params["slurm_partition"] = self.partition
        return params

    def submit(self, job: RunJob) -> None:
        self.executor.update_parameters(**self.parameters(job))
        self.jobs[job] = self.executor.submit(SweepRun(), job)

    def wait_any(self, timeout: float) -> list[tuple[RunJob, Outcome]]:
        deadline = time.monotonic() + timeout
        while True:
            ended = []
            for job, sjob in list(self.jobs.items()):
                if not sjob.done():
                    continue
                del self.jobs[job]
                try:
                    outcome = sjob.result()
                except Exception as exc:  # submitit's FailedJobError / UncompletedJobError
                    text = [t for t in str(exc).strip().splitlines() if t.strip()]
                    first = text[0] if text else ""
                    outcome = Outcome(
                        None,
                        error=f"submitit job {sjob.job_id}: {type(exc).__name__}: {first} "
                        f"(its logs: {sjob.paths.stdout.parent})",
                    )
                ended.append((job, outcome))
            if ended or time.monotonic() >= deadline:
                return ended
            time.sleep(min(0.25, max(0.0, deadline - time.monotonic())))

    def cancel(self, job: RunJob) -> None:
        sjob = self.jobs.pop(job, None)
        if sjob is not None:
            sjob.cancel(check=False)

    def close(self) -> None:
        for job in list(self.jobs):
            self.cancel(job)
