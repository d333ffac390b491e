"""PEARL's gradient step against an older version of the PEARL networks, agent and learner,
in one process.

    git worktree add /tmp/base REV
    .venv/bin/python bench/update_ab.py /tmp/base/src [ENV ...] [--preset cpu] [--rounds N]

Loads the baseline's `bases/pearl/{networks,agent,learner}.py` beside this checkout's and
builds two `pearl` bases of the same config and seed, one on each set (the rest of the
base, the buffers and the batch draw are this checkout's on both sides), past their initial
collection. Then times `Pearl.gradient_step` (batch draw, posterior, update) on each in
alternating rounds, for 1 and 2 torch threads, so that both meet the same machine noise.
Prints ms per step (median over rounds, wall clock and process CPU time) and the median
of the per-round old/new ratios (the speed-up). Before timing, the first steps of both are
compared: `max rel diff` is the largest relative difference of their metrics over them.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

import drat_cli.bases.pearl.base as pearl_base
from drat_cli.components import build
from drat_cli.compose import compose
from drat_cli.perf import tune_allocator

PKG = "drat_cli.bases.pearl"


def load(name: str, path: Path, deps: dict[str, ModuleType]) -> ModuleType:
    """`path` as module `name`, its `from drat_cli.bases.pearl.X import` lines seeing `deps`."""
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    saved = {k: sys.modules[f"{PKG}.{k}"] for k in deps}
    sys.modules.update({f"{PKG}.{k}": m for k, m in deps.items()})
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    finally:
        sys.modules.update({f"{PKG}.{k}": m for k, m in saved.items()})
    return module


def baseline_classes(src: Path) -> tuple[type, type]:
    pkg = src / "drat_cli" / "bases" / "pearl"
    networks = load("baseline_networks", pkg / "networks.py", {})
    agent = load("baseline_agent", pkg / "agent.py", {"networks": networks})
    learner = load("baseline_learner", pkg / "learner.py", {"networks": networks, "agent": agent})
    return agent.PearlAgent, learner.PearlLearner


def make_base(env: str, preset: str, classes: tuple[type, type] | None):
    cfg = compose(env, "pearl", "none", "td", preset=preset, overrides=["run.seed=0"])
    new = pearl_base.PearlAgent, pearl_base.PearlLearner
    if classes is not None:
        pearl_base.PearlAgent, pearl_base.PearlLearner = classes
    try:
        base = build(cfg).base
    finally:
        pearl_base.PearlAgent, pearl_base.PearlLearner = new
    base.initial_collection()
    return base


def time_steps(base, steps: int) -> tuple[float, float]:
    """(wall, process CPU) ms per gradient step over `steps` steps."""
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        base.gradient_step()
    return (time.perf_counter() - w0) / steps * 1e3, (time.process_time() - c0) / steps * 1e3


def max_rel_diff(a: dict, b: dict) -> float:
    worst = 0.0
    for key in a:
        x, y = float(a[key]), float(b[key])
        worst = max(worst, abs(x - y) / max(abs(x), abs(y), 1e-12))
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("baseline_src", type=Path, help="the baseline checkout's src/ folder")
    parser.add_argument(
        "envs", nargs="*", default=["point-robot-goal-params-sparse", "hopper-params"]
    )
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=15, help="gradient steps per round")
    parser.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--check-steps", type=int, default=5)
    args = parser.parse_args()
    tune_allocator()
    old_classes = baseline_classes(args.baseline_src)
    for family in args.envs:
        torch.set_num_threads(1)
        bases = {"old": make_base(family, args.preset, old_classes)}
        bases["new"] = make_base(family, args.preset, None)
        diff = 0.0
        for _ in range(args.check_steps):
            m_old, m_new = bases["old"].gradient_step(), bases["new"].gradient_step()
            diff = max(diff, max_rel_diff(m_old, m_new))
        for threads in args.threads:
            torch.set_num_threads(threads)
            for base in bases.values():
                time_steps(base, 3)  # warm-up at this thread count
            wall: dict[str, list[float]] = {"old": [], "new": []}
            cpu: dict[str, list[float]] = {"old": [], "new": []}
            for r in range(args.rounds):
                for name in ("old", "new") if r % 2 == 0 else ("new", "old"):
                    w, c = time_steps(bases[name], args.steps)
                    wall[name].append(w)
                    cpu[name].append(c)
            wo, wn = np.array(wall["old"]), np.array(wall["new"])
            co, cn = np.array(cpu["old"]), np.array(cpu["new"])
            print(
                f"{family} ({args.preset}, {threads} thread{'s' * (threads > 1)}): ms per step, "
                f"wall old {np.median(wo):.2f} new {np.median(wn):.2f}, "
                f"CPU old {np.median(co):.2f} new {np.median(cn):.2f}; "
                f"speed-up (median per-round old/new) wall {np.median(wo / wn):.2f} "
                f"CPU {np.median(co / cn):.2f}; max rel diff of the first "
                f"{args.check_steps} steps' metrics {diff:.1e}",
                flush=True,
            )


if __name__ == "__main__":
    main()
