"""PEARL's collection against an older version of the collection code, in one process.

    git worktree add /tmp/base REV
    .venv/bin/python bench/collect_ab.py /tmp/base/src [ENV ...] [--rounds N]

Loads the baseline's `run_phases`, `SlotVecEnv.step` and the planar runners' `healthy` and
`observe` beside this checkout's, then times `bench_backends.time_pearl_collect` (one
trajectory of the family's horizon on each of 10 slots) with each set in alternating rounds on the
same base, so that both meet the same machine noise. Prints µs per batched step (best and
median over rounds) and the median of the per-round new/old ratios. Only these four pieces
are swapped: a change elsewhere in collection is not seen.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_backends import pearl_collector, time_pearl_collect  # noqa: E402

import drat_cli.backends.slots as slots  # noqa: E402
import drat_cli.bases.pearl.base as pearl_base  # noqa: E402
import drat_cli.envs.locomotion as locomotion  # noqa: E402
from drat_cli import discovery  # noqa: E402


def load(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def pieces(rollout: ModuleType, slot_env: ModuleType, runners: ModuleType) -> dict:
    return {
        "run_phases": rollout.run_phases,
        "step": slot_env.SlotVecEnv.step,
        "healthy": runners._ForwardParams.healthy,
        "observe": runners._ForwardParams.observe,
    }


def use(p: dict) -> None:
    pearl_base.run_phases = p["run_phases"]
    slots.SlotVecEnv.step = p["step"]
    locomotion._ForwardParams.healthy = p["healthy"]
    locomotion._ForwardParams.observe = p["observe"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("baseline_src", type=Path, help="the baseline checkout's src/ folder")
    parser.add_argument("envs", nargs="*", default=["point-robot-params", "hopper-params"])
    parser.add_argument("--rounds", type=int, default=12)
    args = parser.parse_args()
    torch.set_num_threads(1)
    pkg = args.baseline_src / "drat_cli"
    old = pieces(
        load("baseline_rollout", pkg / "bases" / "pearl" / "rollout.py"),
        load("baseline_slots", pkg / "backends" / "slots.py"),
        load("baseline_locomotion", pkg / "envs" / "locomotion.py"),
    )
    new = pieces(sys.modules["drat_cli.bases.pearl.rollout"], slots, locomotion)
    for family in args.envs:
        base = pearl_collector(family, "mujoco")
        horizon = int(discovery.load("envs", family).max_path_length)  # as bench_backends
        for _ in range(2):  # warm-up: buffers grown, caches filled
            time_pearl_collect(base, horizon)
        times: dict[str, list[float]] = {"old": [], "new": []}
        for _ in range(args.rounds):
            for name, p in (("old", old), ("new", new)):
                use(p)
                times[name].append(time_pearl_collect(base, horizon) / horizon * 1e6)
        o, n = np.array(times["old"]), np.array(times["new"])
        print(
            f"{family}: µs per batched step, best old {o.min():.1f} new {n.min():.1f} "
            f"(new/old {n.min() / o.min():.3f}); median old {np.median(o):.1f} new "
            f"{np.median(n):.1f}; median per-round new/old {np.median(n / o):.3f}"
        )
    use(new)


if __name__ == "__main__":
    main()
