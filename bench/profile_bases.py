"""Where a `cpu`-preset iteration of the MAML and MQL bases spends its time (cProfile).

    .venv/bin/python bench/profile_bases.py [--env ENV] [--bases maml mql] [--top N]

Builds each base (`--preset cpu`, seed 0, no transfer: methods `maml` and `mql`), does its
initial collection and one iteration, then profiles one more iteration on one torch
thread and prints the functions with the most cumulative time in drat_cli (and torch's
optimiser and autograd entry points), as a share of the iteration's wall time (on a
shared machine, wall time includes waits for the CPU; the shares stay comparable).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import torch

from drat_cli.components import build
from drat_cli.compose import compose
from drat_cli.methods import method_plugins
from drat_cli.perf import tune_allocator

KEEP = ("drat_cli", "optim", "autograd", "mujoco", "run_backward")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="point-robot-goal-params-sparse")
    parser.add_argument("--bases", nargs="*", default=["maml", "mql"])
    parser.add_argument("--top", type=int, default=25)
    args = parser.parse_args()
    tune_allocator()
    torch.set_num_threads(1)
    for name in args.bases:
        rel, tgt = method_plugins(name, args.env)
        cfg = compose(args.env, name, rel, tgt, preset="cpu", overrides=["run.seed=0"])
        base = build(cfg).base
        base.initial_collection()
        base.train_iteration(0)
        prof = cProfile.Profile()
        c0 = time.process_time()
        prof.enable()
        base.train_iteration(1)
        prof.disable()
        cpu = time.process_time() - c0
        stats = pstats.Stats(prof)
        total = max(row[3] for row in stats.stats.values())  # type: ignore[attr-defined]
        print(
            f"== {name} on {args.env}: one iteration, {total:.2f} s wall, {cpu:.2f} s CPU "
            "(under cProfile; shares of the wall time)"
        )
        rows = []
        for (file, line, func), (_, ncalls, _, cum, _) in stats.stats.items():  # type: ignore[attr-defined]
            where = f"{file}:{line}({func})"
            if any(k in where for k in KEEP):
                rows.append((cum, ncalls, where.split("site-packages/")[-1].split("src/")[-1]))
        for cum, ncalls, where in sorted(rows, reverse=True)[: args.top]:
            print(f"  {cum / total:6.1%} {cum:7.2f} s {ncalls:7d} calls  {where}")


if __name__ == "__main__":
    main()
