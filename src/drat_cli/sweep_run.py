"""One run of a sweep: where it lives (`RunSpec`), its state there (`run_state`: finished,
resume or fresh) and the `drat train` command that runs it in that state (`command`).

The sweep's driver (drat_cli.sweep) reads these to draw its grid and its display; an
executor's job (drat_cli.executors.base) reads them when the run starts, wherever that
is, so that a retried or requeued job continues from the run's latest checkpoint.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path


@dataclass
class RunSpec:
    env: str
    method: str
    seed: int
    path: Path

    @property
    def label(self) -> str:
        return f"{self.env} · {self.method} · seed {self.seed}"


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
