"""`--executor local` (the default): each run a `drat train` child process of the sweep, as
drat sweep has always run them; the run's state is decided when its process starts."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path
from typing import IO

from drat_cli.executors.base import Outcome, RunJob, die_with_parent, job_command, open_log


class LocalExecutor:
    name = "local"

    def __init__(self) -> None:
        self.procs: dict[RunJob, tuple[subprocess.Popen, IO[str]]] = {}
        self.done: list[tuple[RunJob, Outcome]] = []

    def start(self, sweep_dir: Path) -> None:
        pass

    def submit(self, job: RunJob) -> None:
        state, cmd = job_command(job)
        if state == "finished":  # finished meanwhile (by a lone `drat train --resume`)
            self.done.append((job, Outcome(0, skipped=True)))
            return
        log = open_log(job)
        # the environment is inherited: job.environ holds only variables of this process.
        # A trainer dies with the sweep (a `kill` of the driver alone, not only of its
        # process group), so no orphan holds a run directory that a rerun wants to resume.
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, preexec_fn=die_with_parent()
        )
        self.procs[job] = (proc, log)

    def wait_any(self, timeout: float) -> list[tuple[RunJob, Outcome]]:
        if not self.done:
            time.sleep(timeout)
        ended, self.done = self.done, []
        for job, (proc, log) in list(self.procs.items()):
            if proc.poll() is not None:
                log.close()
                del self.procs[job]
                ended.append((job, Outcome(proc.returncode)))
        return ended

    def cancel(self, job: RunJob) -> None:
        entry = self.procs.pop(job, None)
        if entry is None:
            return
        proc, log = entry
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()

    def close(self) -> None:
        for job in list(self.procs):
            self.cancel(job)
