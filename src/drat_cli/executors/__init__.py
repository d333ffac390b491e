"""Where `drat sweep` runs its runs: `local` (child processes, the default), `ray` (a Ray
cluster or a local Ray instance) or `submitit` (SLURM jobs).

One module per executor, behind `drat_cli.executors.base.Executor` (submit a run, wait for
any, cancel). `ray` and `submitit` are imported only by `make_executor` when chosen, so a
local sweep never imports either; without the package, the error names the extra.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from drat_cli.config import ConfigError
from drat_cli.executors.base import Executor, Outcome, RunJob, execute, log_tail

__all__ = [
    "EXECUTORS",
    "Executor",
    "ExecutorOptions",
    "Outcome",
    "RunJob",
    "execute",
    "log_tail",
    "make_executor",
]

EXECUTORS = ("local", "ray", "submitit")
# the third-party package each executor needs, and so the drat-cli extra that installs it
PACKAGES = {"ray": "ray", "submitit": "submitit"}


@dataclass
class ExecutorOptions:
    """The sweep command's executor options (those of other executors are ignored)."""

    ray_address: str | None = None
    submitit_cluster: str = "slurm"
    slurm_partition: str | None = None
    slurm_time_min: int = 24 * 60
    slurm_cpus: int | None = None  # [the run's torch threads]
    slurm_mem_gb: int | None = None


def import_executor_module(name: str):
    """drat_cli.executors.NAME, or a ConfigError naming the extra when its package is
    missing (ImportError of the package itself; any other import error is not hidden)."""
    try:
        return importlib.import_module(f"drat_cli.executors.{name}")
    except ImportError as exc:
        package = PACKAGES.get(name)
        missing = getattr(exc, "name", None) or ""
        if package and (missing == package or missing.startswith(package + ".")):
            raise ConfigError(
                f"--executor {name} needs the {package!r} package, which is not installed "
                f"here: pip install 'drat-cli[{name}]' (or pip install {package})."
            ) from None
        raise


def make_executor(name: str, options: ExecutorOptions, retries: int, local_cpus: int) -> Executor:
    """The executor `name` (one of EXECUTORS); `local_cpus` sizes a local Ray instance."""
    if name not in EXECUTORS:
        raise ConfigError(f"unknown executor {name!r}; choose one of {', '.join(EXECUTORS)}.")
    module = import_executor_module(name)
    if name == "ray":
        return module.RayExecutor(options.ray_address, retries, local_cpus)
    if name == "submitit":
        return module.SubmititExecutor(
            options.submitit_cluster,
            options.slurm_partition,
            options.slurm_time_min,
            options.slurm_cpus,
            options.slurm_mem_gb,
        )
    return module.LocalExecutor()
