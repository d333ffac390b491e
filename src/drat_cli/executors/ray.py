"""`--executor ray`: each run a Ray task running the local pool's `drat train` command on a
worker; imported only when chosen (the `ray` extra).

The task asks for `num_cpus` = the run's torch threads, and Ray retries it (`max_retries`)
when its worker or node is lost; the task decides the run's state from the run directory
when it starts, so a retried task resumes the run. `--ray-address` (or RAY_ADDRESS) joins a
running cluster; otherwise a local Ray instance is started, without the dashboard, and
shut down at the end of the sweep. Every node must see the sweep directory at the same
path: before submitting anything, a task on every node looks for a sentinel file the
driver wrote there.
"""

from __future__ import annotations

import logging
import os
import socket
import uuid
from pathlib import Path
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from drat_cli.config import ConfigError
from drat_cli.executors.base import Outcome, RunJob, execute

SENTINEL_PREFIX = ".drat-shared-"
CHECK_TIMEOUT_S = 120.0  # a node's answer to the shared-directory check
LOCAL_OBJECT_STORE = 256 * 1024**2  # runs return a few bytes; the default is 30% of RAM


def _run(job: RunJob) -> Outcome:
    return execute(job)


def _read_sentinel(path: str) -> tuple[str, str | None]:
    """(this node's host name, the sentinel's text or None when this node cannot see it)"""
    try:
        text: str | None = Path(path).read_text()
    except OSError:
        text = None
    return socket.gethostname(), text


run_remote = ray.remote(_run)
read_sentinel_remote = ray.remote(_read_sentinel)


def write_sentinel(sweep_dir: Path) -> tuple[Path, str]:
    token = uuid.uuid4().hex
    path = sweep_dir / f"{SENTINEL_PREFIX}{token}"
    path.write_text(token)
    return path, token


class RayExecutor:
    name = "ray"

    def __init__(self, address: str | None, retries: int, local_cpus: int) -> None:
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        self.retries = retries
        self.local_cpus = local_cpus
        self.owned = False  # this executor started the Ray instance (and shuts it down)
        self.refs: dict[Any, RunJob] = {}

    def start(self, sweep_dir: Path) -> None:
        if not ray.is_initialized():
            quiet: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
            try:
                if self.address:
                    ray.init(address=self.address, **quiet)
                else:
                    ray.init(
                        address="local",
                        num_cpus=self.local_cpus,
                        include_dashboard=False,
                        object_store_memory=LOCAL_OBJECT_STORE,
                        **quiet,
                    )
                    self.owned = True
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = f"the Ray cluster at {self.address!r}" if self.address else "Ray"
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise ConfigError(
                    f"cannot start or join {where} ({first}); check --ray-address / "
                    "RAY_ADDRESS (`ray status` on the head node shows it), or leave both "
                    "unset to run on a local Ray instance."
                ) from None
        self.check_shared(sweep_dir)

    def check_shared(self, sweep_dir: Path) -> None:
        """Refuse (ConfigError) a sweep directory that some node does not see at its path."""
        path, token = write_sentinel(sweep_dir)
        try:
            nodes = [n for n in ray.nodes() if n.get("Alive") and n.get("Resources", {})]
            refs = {
                read_sentinel_remote.options(
                    num_cpus=0,
                    scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False),
                ).remote(str(path)): n
                for n in nodes
            }
            ready, late = ray.wait(list(refs), num_returns=len(refs), timeout=CHECK_TIMEOUT_S)
            blind = []
            for ref in ready:
                host, text = ray.get(ref)
                if text != token:
                    blind.append(f"{host} ({refs[ref].get('NodeManagerAddress', '?')})")
            silent = [
                f"{refs[r].get('NodeManagerHostname', '?')} "
                f"({refs[r].get('NodeManagerAddress', '?')})"
                for r in late
            ]
        finally:
            path.unlink(missing_ok=True)
        if blind:
            raise ConfigError(
                f"the sweep directory {str(sweep_dir)!r} is not shared with every Ray node: "
                f"{', '.join(blind)} cannot see {str(path)!r}. Every node must see it at the "
                "same path (a shared filesystem such as NFS mounted alike everywhere, see "
                "docs/scaling.md); nothing was submitted."
            )
        if silent:
            raise ConfigError(
                f"the shared-directory check got no answer in {CHECK_TIMEOUT_S:.0f} s from "
                f"Ray node(s) {', '.join(silent)}; nothing was submitted. `ray status` shows "
                "the cluster's nodes."
            )

    def submit(self, job: RunJob) -> None:
        ref = run_remote.options(
            num_cpus=job.threads,
            max_retries=self.retries,
            retry_exceptions=False,  # a failed run is an exit code; worker loss is retried
            name=f"drat {job.label}",
        ).remote(job)
        self.refs[ref] = job

    def wait_any(self, timeout: float) -> list[tuple[RunJob, Outcome]]:
        if not self.refs:
            return []
        ready, _ = ray.wait(list(self.refs), num_returns=1, timeout=timeout)
        if ready:  # and whatever else has ended meanwhile
            ready, _ = ray.wait(list(self.refs), num_returns=len(self.refs), timeout=0)
        ended = []
        for ref in ready:
            job = self.refs.pop(ref)
            try:
                outcome = ray.get(ref)
            except ray.exceptions.RayError as exc:
                text = str(exc).strip().splitlines()
                outcome = Outcome(
                    None, error=f"ray: {type(exc).__name__}: {text[0] if text else ''}"
                )
            ended.append((job, outcome))
        return ended

    def cancel(self, job: RunJob) -> None:
        for ref, j in list(self.refs.items()):
            if j == job:
                ray.cancel(ref, force=True)  # the worker dies, and its trainer with it
                del self.refs[ref]

    def close(self) -> None:
        for job in list(self.refs.values()):
            self.cancel(job)
        if self.owned:
            ray.shutdown()
            self.owned = False
