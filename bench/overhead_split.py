"""Where DRaT's time over PEARL goes: one profiled iteration of each, split by component.

    .venv/bin/python bench/overhead_split.py [ENV ...] [--steps N] [--threads N] [--set K=V ...]

Builds and warms up `pearl` and `drat` exactly as bench/bench_overhead.py does
(`drat_cli.bench.warm_overhead_agents`: each family's registry settings, `--steps` gradient
steps per iteration, 400 initial steps, the initial collection and one iteration), then
runs one more iteration of each under cProfile and prints the cumulative seconds of the
parts an iteration is made of: collection, the gradient steps (the SAC/KL update and, for
drat, the transferred windows' evaluation and targets), and the transfer's
once-per-iteration work (fitting p_ψ, w_d, the end-of-iteration diagnostics). cProfile
adds a few per cent; the split, not the totals, is what it is for. `--set` adds config
overrides to both methods (e.g. `base.transfer_losses=critic`, which only the
transferring method reads).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import time

import torch

from drat_cli.bench import warm_overhead_agents

# (label, file suffix, function name) of the parts reported
PARTS = (
    ("collection", "pearl/base.py", "collect"),
    ("gradient steps", "pearl/base.py", "gradient_step"),
    ("  SAC/KL update", "pearl/learner.py", "update"),
    ("  transferred windows: values and targets", "transfer/component.py", "critic_rows"),
    ("transfer, once per iteration", "transfer/component.py", "prepare"),
    ("  fit p_ψ", "transfer/component.py", "fit_dynamics"),
    ("  w_d", "targets/drae.py", "dynamics_weights"),
    ("  end of iteration (ρ_l, value errors)", "transfer/component.py", "end_iteration"),
)


def cumulative(stats: pstats.Stats, suffix: str, name: str) -> float:
    raw = stats.stats  # type: ignore[attr-defined]  # {(file, line, func): (cc, nc, tt, ct, callers)}
    return sum(v[3] for (f, _, fn), v in raw.items() if fn == name and f.endswith(suffix))


def split(
    env: str,
    steps: int | None,
    extra: tuple[str, ...] = (),
    methods: tuple[str, ...] = ("pearl", "drat"),
    preset: str | None = None,
) -> dict[str, dict[str, float]]:
    agents = warm_overhead_agents(env, steps, extra, methods=methods, preset=preset)
    out: dict[str, dict[str, float]] = {}
    for method, base in agents.items():
        profile = cProfile.Profile()
        t0 = time.perf_counter()
        profile.enable()
        base.train_iteration(1)
        profile.disable()
        total = time.perf_counter() - t0
        stats = pstats.Stats(profile)
        out[method] = {"iteration": total}
        out[method].update({label: cumulative(stats, f, fn) for label, f, fn in PARTS})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "envs", nargs="*", default=["point-robot-goal-params-sparse", "hopper-params"]
    )
    parser.add_argument("--steps", type=int, default=150, help="0: the preset's own")
    parser.add_argument("--methods", default="pearl,drat", help="the two methods compared")
    parser.add_argument("--preset", default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    result = {}
    for env in args.envs:
        ref, new = args.methods.split(",")
        parts = split(env, args.steps or None, tuple(args.set), (ref, new), args.preset)
        result[env] = parts
        sets = f", {' '.join(args.set)}" if args.set else ""
        print(f"\n{env}, {args.steps} gradient steps, {args.threads} torch threads{sets} (seconds)")
        print(f"{'':44s} {ref:>8s} {new:>8s}")
        for label in ("iteration", *(p[0] for p in PARTS)):
            print(f"{label:44s} {parts[ref][label]:8.2f} {parts[new][label]:8.2f}")
        a, b = parts[ref]["gradient steps"], parts[new]["gradient steps"]
        print(f"per gradient step, {new} / {ref}: {b / a:.2f}")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
