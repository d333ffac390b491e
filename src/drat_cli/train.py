"""The training loop around a base: run directory, logging, checkpoints, resume, evaluation."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from rich.console import Console

from drat_cli import __version__, checkpoint, registry
from drat_cli.config import ConfigError, load_resolved, to_yaml
from drat_cli.logging import LiveDisplay, ProgressCSV, TensorBoardLog

LATEST = "latest.pt"
FAULT_ENV = (
    "DRAT_FAULT"  # test hook: "before-checkpoint:K" or "after-checkpoint:K" kills the process
)


def inject_fault(point: str, iteration: int) -> None:
    """Die like a killed process at `point` of iteration K when DRAT_FAULT asks (tests only)."""
    if os.environ.get(FAULT_ENV) == f"{point}:{iteration}":
        os._exit(137)


class RunError(Exception):
    """A run directory that cannot be used as asked (exists already, nothing to resume...)."""


@dataclass
class Components:
    family: Any
    backend: Any
    relabeler: Any
    target: Any
    base: Any


def build(cfg: DictConfig) -> Components:
    """Instantiate the plugins a config names, checking the family/backend pairing."""
    try:
        family = registry.load("envs", cfg.env.name)(cfg.env)
        backend_name = cfg.env.backend or family.backends[0]
        if backend_name not in family.backends:
            registry.entry_point("backends", backend_name)  # unknown names get the usual error
            raise ConfigError(
                f"env {family.name!r} does not run on backend {backend_name!r}; "
                f"its backends: {', '.join(family.backends)}."
            )
        backend = registry.load("backends", backend_name)()
        relabeler = registry.load("relabelers", cfg.relabel.name)(cfg.relabel)
        relabeler.check_family(family)
        target = registry.load("targets", cfg.target.name)(cfg.target)
        base = registry.load("bases", cfg.base.name)(cfg, family, backend, relabeler, target)
    except registry.PluginError as exc:
        raise ConfigError(str(exc)) from None
    except ValueError as exc:  # plugins reject bad config values with ValueError
        raise ConfigError(str(exc)) from None
    return Components(family, backend, relabeler, target, base)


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
        ep = registry.entry_point(group, cfg[section].name)
        dist = getattr(ep, "dist", None)
        out[section] = {
            "name": cfg[section].name,
            "entry_point": ep.value,
            "distribution": dist.name if dist else "unknown",
            "version": dist.version if dist else "unknown",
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
        "base": comps.base.state_dict(buffers=buffers),  # holds the transfer component's state
    }


def restore(comps: Components, payload: dict, weights_only: bool = False) -> None:
    comps.base.load_state_dict(payload["base"], weights_only=weights_only)


def prepare_new_run(run_dir: Path, cfg: DictConfig) -> None:
    if run_dir.exists() and any(run_dir.iterdir()):
        raise RunError(
            f"run directory {str(run_dir)!r} already exists and is not empty; choose another "
            f"--run-dir, or continue it with `drat train --resume {run_dir}`."
        )
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(to_yaml(cfg))
    (run_dir / "metadata.json").write_text(json.dumps(run_metadata(cfg), indent=2) + "\n")


def load_run_config(run_dir: Path) -> DictConfig:
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise RunError(f"{str(run_dir)!r} is not a drat run directory (no config.yaml).")
    return load_resolved(path.read_text(), str(path))


def train(
    cfg: DictConfig,
    run_dir: Path,
    resume: bool = False,
    quiet: bool = False,
    console: Console | None = None,
) -> dict[str, Any]:
    """Train until `run.iterations`; returns the last progress row."""
    console = console or Console()
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "checkpoints"
    torch.set_num_threads(int(cfg.run.threads))
    payload = None
    if resume:
        latest = ckpt_dir / LATEST
        if not latest.is_file():
            raise RunError(
                f"{str(run_dir)!r} has no checkpoint to resume from ({latest} is missing); "
                "the run stopped before its first iteration finished, so start it again."
            )
        payload = checkpoint.load(latest)
    elif run_dir.exists() and any(run_dir.iterdir()):
        prepare_new_run(run_dir, cfg)  # raises: never write into an existing run
    comps = build(cfg)  # bad plugin config fails here, before anything is written
    if payload is None:
        prepare_new_run(run_dir, cfg)
    progress = ProgressCSV(run_dir / "progress.csv")
    start = 0
    if payload is not None:
        restore(comps, payload)
        start = int(payload["iteration"]) + 1
        progress.truncate_after(start - 1)
    tb = TensorBoardLog(run_dir / "tb", bool(cfg.run.tensorboard), console)
    total = int(cfg.run.iterations)
    title = (
        f"drat train · {cfg.env.name} · {cfg.base.name} · {cfg.relabel.name} · {cfg.target.name}"
    )
    row: dict[str, Any] = {}
    with LiveDisplay(console, total, start, quiet, title, comps.base.display) as live:
        if payload is None:
            live.status("initial collection")
            comps.base.initial_collection()
        for it in range(start, total):
            live.status("training")
            t0 = time.perf_counter()
            metrics = comps.base.train_iteration(it)
            t_train = time.perf_counter() - t0
            row = {"iteration": it, "env_steps": comps.base.env_steps()}
            t1 = time.perf_counter()
            if (it + 1) % int(cfg.run.eval_every) == 0 or it == total - 1:
                live.status("evaluating")
                for split in ("test", "train"):
                    res = comps.base.evaluate(split, None, eval_rng(cfg.run.seed, it, split))
                    row[f"eval/return_{split}"] = res["mean"]
                    row[f"eval/return_{split}_std"] = res["std"]
            else:
                row["eval/return_test"] = row["eval/return_train"] = float("nan")
                row["eval/return_test_std"] = row["eval/return_train_std"] = float("nan")
            row.update({k: v for k, v in metrics.items()})
            row["time/train_s"] = t_train
            row["time/eval_s"] = time.perf_counter() - t1
            row["time/iteration_s"] = time.perf_counter() - t0
            progress.append(row)
            tb.log(row, row["env_steps"])
            inject_fault("before-checkpoint", it)
            checkpoint.save(ckpt_dir / LATEST, checkpoint_payload(cfg, comps, it, buffers=True))
            inject_fault("after-checkpoint", it)
            every = int(cfg.run.checkpoint_every)
            if every > 0 and (it + 1) % every == 0:
                checkpoint.save(
                    ckpt_dir / f"iter_{it:06d}.pt",
                    checkpoint_payload(cfg, comps, it, buffers=False),
                )
            live.update(row)
    tb.close()
    try:
        from drat_cli.plots import plot_run

        plot_run(run_dir)
    except Exception as exc:  # plots are a convenience; a plotting failure must not lose a run
        console.print(f"[yellow]could not draw plots: {exc}[/]")
    return row


def evaluate_checkpoint(
    path: Path, split: str, episodes: int | None, seed: int, backend: str | None = None
) -> dict[str, Any]:
    """Rebuild the agent from the checkpoint's embedded config and run the base's evaluation."""
    payload = checkpoint.load(path)
    cfg = load_resolved(payload["config"], f"{path} (embedded config)")
    if backend:
        cfg.env.backend = backend
    torch.set_num_threads(int(cfg.run.threads))
    comps = build(cfg)
    restore(comps, payload, weights_only=True)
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
