"""The training loop around a base: logging, checkpoints, the NaN guard, resume, evaluation.

What may be done with a run directory (new run, resume, restart) is decided in
`drat_cli.rundir`; this module holds the directory's lock while it trains. The plugins a
run trains are built from its config in `drat_cli.components`; restoring a checkpoint into
them (after checking that it fits) is here.
"""

from __future__ import annotations

import errno
import math
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from rich.console import Console
from rich.markup import escape

from drat_cli import __version__, checkpoint, discovery, manifest, perf, rundir
from drat_cli.components import Components, build
from drat_cli.config import to_yaml
from drat_cli.logging import LiveDisplay, ProgressCSV, TensorBoardLog
from drat_cli.run_env import FAULT_ENV, NO_PLOTS_ENV
from drat_cli.rundir import CHECKPOINTS, LATEST, RunError
from drat_cli.runlock import DirectoryLock

__all__ = ["RunError", "DivergedError", "train", "resume_run", "evaluate_checkpoint"]

FAULT_POINTS = ("before-checkpoint", "after-snapshot", "after-checkpoint")
DIVERGED_EXIT = 3  # the exit code of `drat train` when training produced NaN or inf
# the metrics whose non-finite values stop training (losses, and gradient norms if reported)
GUARDED_METRICS = ("loss/", "grad/")


class SimulatedCrash(BaseException):
    """A kill at a fault point, simulated in-process (DRAT_FAULT=raise:POINT:K; tests only).

    A BaseException, so that no `except Exception` handler catches it. On the way out the
    run directory is left as a kill leaves it: the lock is dropped the way the kernel drops
    it, with the PID still in the lock file (`DirectoryLock.__exit__`); no plots are drawn;
    the only cleanup that runs closes the TensorBoard writer, which is flushed after every
    row anyway. progress.csv and checkpoints are closed files at every fault point."""

    simulates_kill = True  # read by DirectoryLock.__exit__


def inject_fault(point: str, iteration: int) -> None:
    """Die like a killed process at `point` of iteration K when DRAT_FAULT asks (tests only)."""
    fault = os.environ.get(FAULT_ENV)
    if not fault:
        return
    if fault == f"{point}:{iteration}":
        os._exit(137)
    if fault == f"raise:{point}:{iteration}":
        raise SimulatedCrash(f"{FAULT_ENV}={fault}")


class DivergedError(RunError):
    """Training produced NaN or inf; nothing of that iteration was written."""

    exit_code = DIVERGED_EXIT


DISK_FULL_EXIT = 4  # `drat train` stopped because a write found the disk full
INTERRUPT_EXITS = {signal.SIGINT: 130, signal.SIGTERM: 143}  # 128 + the signal, as shells do


class DiskFullError(RunError):
    """A write of the run found no space left; what is on disk is the last good state."""

    exit_code = DISK_FULL_EXIT


class InterruptedRun(RunError):
    """SIGINT or SIGTERM stopped training; the last checkpoint is intact."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class _Terminated(BaseException):
    """SIGTERM, raised where the process is (as SIGINT raises KeyboardInterrupt)."""


@contextmanager
def sigterm_raises() -> Iterator[None]:
    """Within: SIGTERM raises _Terminated, so that training stops the way SIGINT stops it
    (the main thread only; elsewhere SIGTERM keeps its handler)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise _Terminated()

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def last_good(run_dir: Path, saved: int) -> str:
    """Which checkpoint a resume of `run_dir` continues from (`saved`: its iteration, −1:
    none yet), for error messages."""
    if saved < 0:
        return "no checkpoint had been written yet, so a resume starts from iteration 0"
    return f"the last good checkpoint is {run_dir / CHECKPOINTS / LATEST} (iteration {saved})"


def file_identity(path: Path) -> tuple[int, int] | None:
    """(inode, mtime) of `path`, None when absent: an atomic save replaces both."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def eval_rng(seed: int, iteration: int, split: str) -> np.random.Generator:
    """Evaluation draws from its own stream, so evaluating never changes training."""
    return np.random.default_rng([int(seed), int(iteration), 0 if split == "test" else 1])


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def plugin_versions(cfg: DictConfig) -> dict[str, dict[str, str]]:
    out = {}
    for section, group in (
        ("env", "envs"),
        ("base", "bases"),
        ("relabel", "relabelers"),
        ("target", "targets"),
    ):
        ep = discovery.entry_point(group, cfg[section].name)
        distribution, version = discovery._dist_of(ep)
        out[section] = {
            "name": cfg[section].name,
            "entry_point": ep.value,
            "distribution": distribution,
            "version": version,
        }
    return out


def run_metadata(cfg: DictConfig) -> dict[str, Any]:
    return {
        "command": sys.argv,
        "drat_version": __version__,
        "plugins": plugin_versions(cfg),
        "git_commit": git_commit(),
        "start_time": datetime.now(timezone.utc).isoformat(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "host": platform.node(),
    }


def checkpoint_payload(cfg: DictConfig, comps: Components, iteration: int, buffers: bool) -> dict:
    return {
        "config": to_yaml(cfg),
        "iteration": int(iteration),
        "spec": run_spec(cfg, comps),
        "base": comps.base.state_dict(buffers=buffers),  # holds the transfer component's state
    }


def run_spec(cfg: DictConfig, comps: Components) -> dict[str, Any]:
    """What a checkpoint was trained for, checked against the config that loads it."""
    fam = comps.family
    return {
        "env": str(cfg.env.name),
        "base": str(cfg.base.name),
        "relabel": str(cfg.relabel.name),
        "target": str(cfg.target.name),
        "obs_dim": int(fam.obs_dim),
        "action_dim": int(fam.action_dim),
        "n_tasks": len(fam.tasks),
    }


def fresh_state(comps: Components, weights_only: bool) -> dict[str, Any]:
    return {"base": comps.base.state_dict(buffers=not weights_only)}


def restore(comps: Components, payload: dict, weights_only: bool = False, path: Any = "") -> None:
    """Load a checkpoint into freshly built components, after checking that it fits them;
    every way it can fail is a CheckpointError."""
    where = str(path)
    checkpoint.require_entries(payload, where)
    spec = payload.get("spec")
    if isinstance(spec, dict):
        expected = run_spec(comps.cfg, comps)
        wrong = [
            f"{k} {spec.get(k)!r} (this config: {v!r})"
            for k, v in expected.items()
            if k in spec and spec.get(k) != v
        ]
        if wrong:
            raise checkpoint.CheckpointError(
                f"{where!r} was written for another run: {'; '.join(wrong)}."
            )
    bad = checkpoint.nonfinite(payload["base"], "base")
    if bad:
        raise checkpoint.CheckpointError(
            f"{where!r} holds non-finite values (NaN or inf) in {checkpoint.summarise(bad)}; "
            "a diverged agent is never evaluated or trained on. Use an earlier checkpoint "
            "(checkpoints/iter_NNNNNN.pt) or start a new run."
        )
    problems = []
    for key, fresh in fresh_state(comps, weights_only).items():
        problems += checkpoint.mismatches(payload[key], fresh, key)
    if problems:
        raise checkpoint.CheckpointError(
            f"{where!r} does not fit the agent its config builds: {checkpoint.summarise(problems)}."
        )
    try:
        comps.base.load_state_dict(payload["base"], weights_only=weights_only)
    except Exception as exc:  # whatever a plugin's load_state_dict raises on a bad state
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise checkpoint.CheckpointError(
            f"{where!r} does not fit the agent its config builds: {type(exc).__name__}: {first}"
        ) from None


def train(
    cfg: DictConfig,
    run_dir: Path,
    resume: bool = False,
    quiet: bool = False,
    console: Console | None = None,
) -> dict[str, Any]:
    """A new run of `cfg` in `run_dir` (or `resume(run_dir)` when `resume`); returns the
    last progress row."""
    if resume:
        return resume_run(run_dir, [], quiet=quiet, console=console)
    console = console or Console()
    run_dir = Path(run_dir)
    rundir.check_new_run_dir(run_dir)  # refuse before building anything
    perf.set_threads(int(cfg.run.threads))
    comps = build(cfg)  # bad plugin config fails here, before anything is written
    show_notices(console, comps)
    rundir.create_run_dir(run_dir)
    with DirectoryLock(run_dir, "run directory"):
        rundir.write_new_run(run_dir, cfg, run_metadata(cfg))
        console.print(f"run directory: [bold]{escape(str(run_dir))}[/]")
        return run_loop(cfg, comps, run_dir, None, quiet, console)


def show_notices(console: Console, comps: Components) -> None:
    for notice in comps.notices:
        console.print(f"[yellow]note:[/] {escape(notice)}", highlight=False, soft_wrap=True)


def resume_run(
    run_dir: Path,
    overrides: list[str] | tuple[str, ...] = (),
    quiet: bool = False,
    console: Console | None = None,
) -> dict[str, Any]:
    """Continue the run in `run_dir` (see `drat_cli.rundir` for the policy)."""
    console = console or Console()
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunError(f"--resume {str(run_dir)!r} is a file, not a run directory.")
    if not (run_dir / "config.yaml").is_file():
        raise RunError(f"{str(run_dir)!r} is not a drat run directory (no config.yaml).")
    with DirectoryLock(run_dir, "run directory"):
        plan = rundir.plan_resume(run_dir, list(overrides))
        cfg = plan.cfg
        if plan.finished:
            console.print(
                f"{run_dir} has already finished its {plan.done} iterations; nothing to do "
                f"(give run.iterations={plan.done + 1} or more to continue it)."
            )
            return {}
        perf.set_threads(int(cfg.run.threads))
        comps = build(cfg)
        show_notices(console, comps)
        latest = run_dir / CHECKPOINTS / LATEST
        if plan.payload is not None:
            restore(comps, plan.payload, path=latest)
        # decided and checked: from here on the directory changes
        rundir.remove_stale_temp_files(run_dir)
        if plan.rewrite_config:
            rundir.write_text_atomic(run_dir / "config.yaml", to_yaml(cfg))
        if plan.payload is None:
            console.print(
                f"{run_dir} stopped before its first checkpoint: starting it again from "
                "iteration 0 with its config.yaml."
            )
            rundir.reset_for_restart(run_dir, run_metadata(cfg))
        else:
            write_missing_snapshot(cfg, comps, run_dir, plan.done - 1)
        return run_loop(cfg, comps, run_dir, plan.payload, quiet, console)


def write_missing_snapshot(cfg: DictConfig, comps: Components, run_dir: Path, it: int) -> None:
    """Runs written before snapshots came first may lack iter_K.pt of their last iteration."""
    every = int(cfg.run.checkpoint_every)
    path = run_dir / CHECKPOINTS / f"iter_{it:06d}.pt"
    if every > 0 and (it + 1) % every == 0 and not path.exists():
        manifest.record(run_dir, path)
        checkpoint.save(path, checkpoint_payload(cfg, comps, it, buffers=False))


def check_checkpointable(cfg: DictConfig, comps: Components, it: int) -> None:
    """The relabeler's and the target's state through a checkpoint's round trip (`torch.save`
    then `torch.load(weights_only=True)`), before iteration `it` is written: state that a
    checkpoint cannot hold would otherwise surface only when `drat eval` or `--resume`
    reads the run's checkpoint, after the whole run."""
    for group, section, obj in (
        ("relabelers", "relabel", comps.relabeler),
        ("targets", "target", comps.target),
    ):
        problem = checkpoint.weights_only_problem(obj.state_dict(), f"{section}.state_dict()")
        if problem:
            name = str(cfg[section].name)
            dist, version = discovery._dist_of(discovery.entry_point(group, name))
            raise RunError(
                f"training stopped at iteration {it}, before its checkpoint was written: "
                f"the {discovery._kind('drat.' + group)} {name!r} ({dist} {version}) keeps "
                f"state a checkpoint cannot hold: {problem}. `drat eval` and `--resume` could "
                "never read such a checkpoint, so the run stops now rather than at its end; "
                "fix the plugin's state_dict and start the run again."
            )


def step_size_keys(base_cfg: Any) -> list[str]:
    """The base's keys that usually make a run diverge: its learning rates (`*lr`) and its
    reward scale, as `base.<key>`."""
    keys = [str(k) for k in base_cfg.keys()]
    return [f"base.{k}" for k in keys if k == "lr" or k.endswith("_lr") or k == "reward_scale"]


def diverged(run_dir: Path, it: int, what: str, base_cfg: Any) -> DivergedError:
    """The error for non-finite numbers at iteration `it`, naming what is kept and the
    run base's step sizes (step_size_keys)."""
    latest = run_dir / CHECKPOINTS / LATEST
    if latest.is_file() and it > 0:
        kept = (
            f"{latest} still holds iteration {it - 1}, the last finite state, and "
            f"progress.csv ends there"
        )
    else:
        kept = "no checkpoint had been written yet, so there is nothing to resume"
    return DivergedError(
        f"training stopped at iteration {it} on a number that is not finite (NaN or inf): "
        f"{what}. Nothing of iteration {it} was written: {kept}. The usual cause is a "
        f"learning rate or reward scale too large for this family "
        f"({', '.join(step_size_keys(base_cfg))}); "
        "start a new run with smaller values, since resuming this one would repeat the same "
        f"numbers (exit code {DIVERGED_EXIT})."
    )


def guarded_metrics(metrics: dict[str, Any]) -> list[str]:
    return [
        f"{k} = {v}"
        for k, v in metrics.items()
        if k.startswith(GUARDED_METRICS)
        and isinstance(v, (int, float))
        and not math.isfinite(float(v))
    ]


def run_loop(
    cfg: DictConfig,
    comps: Components,
    run_dir: Path,
    payload: dict | None,
    quiet: bool,
    console: Console,
) -> dict[str, Any]:
    """Iterations from the checkpoint `payload` (restored already) or from scratch, until
    `run.iterations`. Call with the run directory's lock held."""
    ckpt_dir = run_dir / CHECKPOINTS
    manifest.record(run_dir, "progress.csv", ckpt_dir / LATEST)
    progress = ProgressCSV(run_dir / "progress.csv")
    start = 0
    if payload is not None:
        start = int(payload["iteration"]) + 1
        progress.truncate_after(start - 1)
    tb = TensorBoardLog(run_dir / "tb", bool(cfg.run.tensorboard), console)
    if tb.files:
        manifest.record(run_dir, *tb.files)
    total = int(cfg.run.iterations)
    title = (
        f"drat train · {cfg.env.name} · {cfg.base.name} · {cfg.relabel.name} · {cfg.target.name}"
    )
    row: dict[str, Any] = {}
    it, saved = start, start - 1  # the iteration running, the last one checkpointed
    # (iteration, latest.pt's identity before) while latest.pt is written: a signal that
    # lands after the atomic rename but before `saved = it` still names the new checkpoint
    pending: tuple[int, tuple[int, int] | None] | None = None
    writing = run_dir / "progress.csv"
    try:
        with (
            sigterm_raises(),
            LiveDisplay(console, total, start, quiet, title, comps.base.display) as live,
        ):
            if payload is None:
                live.status("initial collection")
                comps.base.initial_collection()
            for it in range(start, total):
                live.status("training")
                t0 = time.perf_counter()
                metrics = comps.base.train_iteration(it)
                bad = guarded_metrics(metrics)
                if bad:
                    raise diverged(run_dir, it, ", ".join(bad), cfg.base)
                t_train = time.perf_counter() - t0
                row = {"iteration": it, "env_steps": comps.base.env_steps()}
                t1 = time.perf_counter()
                if (it + 1) % int(cfg.run.eval_every) == 0 or it == total - 1:
                    live.status("evaluating")
                    for split in ("test", "train"):
                        res = comps.base.evaluate(split, None, eval_rng(cfg.run.seed, it, split))
                        row[f"eval/return_{split}"] = res["mean"]
                        row[f"eval/return_{split}_std"] = res["std"]
                        # a base's returns at other stages (maml: pre-update, each inner step)
                        for stage, value in res.get("returns", {}).items():
                            row[f"eval/return_{split}_{stage}"] = value
                else:
                    row["eval/return_test"] = row["eval/return_train"] = float("nan")
                    row["eval/return_test_std"] = row["eval/return_train_std"] = float("nan")
                row.update({k: v for k, v in metrics.items()})
                row["time/train_s"] = t_train
                row["time/eval_s"] = time.perf_counter() - t1
                row["time/iteration_s"] = time.perf_counter() - t0
                state = checkpoint_payload(cfg, comps, it, buffers=True)
                if it == start:  # this process's first checkpoint: fail now, not at the end
                    check_checkpointable(cfg, comps, it)
                bad = checkpoint.nonfinite(state["base"], "base")
                if bad:  # parameters or optimiser state: checked before anything is written
                    what = f"the agent's state in {checkpoint.summarise(bad)}"
                    raise diverged(run_dir, it, what, cfg.base)
                writing = run_dir / "progress.csv"
                progress.append(row)
                writing = run_dir / "tb"
                tb.log(row, row["env_steps"])
                inject_fault("before-checkpoint", it)
                every = int(cfg.run.checkpoint_every)
                if every > 0 and (it + 1) % every == 0:  # the snapshot first: see rundir
                    writing = ckpt_dir / f"iter_{it:06d}.pt"
                    manifest.record(run_dir, writing)
                    checkpoint.save(writing, checkpoint_payload(cfg, comps, it, buffers=False))
                inject_fault("after-snapshot", it)
                writing = ckpt_dir / LATEST
                pending = (it, file_identity(writing))
                checkpoint.save(writing, state)
                saved = it
                pending = None
                inject_fault("after-checkpoint", it)
                live.update(row)
    except (KeyboardInterrupt, _Terminated) as exc:
        sig = signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM
        if pending is not None and file_identity(ckpt_dir / LATEST) != pending[1]:
            saved = pending[0]  # interrupted after the rename that completed the save
        raise InterruptedRun(
            f"interrupted ({sig.name}) at iteration {it}; {last_good(run_dir, saved)}. Resume with "
            f"`drat train --resume {run_dir}` (exit code {INTERRUPT_EXITS[sig]}).",
            INTERRUPT_EXITS[sig],
        ) from None
    except OSError as exc:
        if not is_disk_full(exc):
            raise
        raise DiskFullError(
            f"training stopped at iteration {it}: the disk is full ({exc.strerror}) while "
            f"writing {exc.filename or writing}; {last_good(run_dir, saved)}, and the run "
            "directory is otherwise as it was. Free some space and continue with "
            f"`drat train --resume {run_dir}` (exit code {DISK_FULL_EXIT})."
        ) from None
    finally:
        tb.close()
    if os.environ.get(NO_PLOTS_ENV, "") in ("", "0"):
        try:
            from drat_cli.plots import plot_run

            plot_run(run_dir)
        except Exception as exc:  # plots are a convenience: a plotting failure must not lose a run
            console.print(f"[yellow]could not draw plots: {exc}[/]")
    return row


def evaluate_checkpoint(
    path: Path,
    split: str,
    episodes: int | None,
    seed: int,
    backend: str | None = None,
    device: str | None = None,
) -> dict[str, Any]:
    """Rebuild the agent from the checkpoint's embedded config and run the base's evaluation
    (oyster's protocol: the returns of the last exploration trajectory on every task).
    Checkpoints are read onto the CPU and copied into the agent wherever `device` puts it,
    so one written on cuda evaluates on cpu and the other way round."""
    payload, cfg = rundir.load_checkpoint(path)
    if backend:
        cfg.env.backend = backend
    if device:
        cfg.run.device = device
    perf.set_threads(int(cfg.run.threads))
    # unchecked: the weights of a run whose relabeler state a checkpoint cannot hold
    # (written before drat checked it) still evaluate
    comps = build(cfg, check=False)
    restore(comps, payload, weights_only=True, path=path)
    rng = np.random.default_rng(int(seed))
    result = comps.base.evaluate(split, episodes, rng)
    result.update(
        {
            "checkpoint": str(path),
            "iteration": int(payload["iteration"]),
            "seed": int(seed),
            "env": cfg.env.name,
            "episodes": episodes if episodes is not None else comps.base.num_evals,
        }
    )
    return result
