"""`drat estimate`'s time per family, and its rollouts' rate against a bare `mj_step` loop.

    .venv/bin/python bench/bench_estimate.py [--envs E1,E2] [--pairs 20] [--quick]

For each family (default: point-robot-goal-params-sparse, point-robot-params,
hopper-params), `drat estimate` with the experiment's configuration (docs/estimate.md):
every built-in target (td, is, dr, drae with each kernel, drae-mb, and dr2 with both
traces where it is registered), the learned ensemble model, η ∈ {0, 0.1, 0.3}, mismatch
0–3, `--pairs` pairs, seed 0, the truth's rollouts in `--workers` (2) processes. Reported
per family: the wall time of the whole command, the
part spent in the truth's rollouts, and the rollouts' environment steps per second.

The reference is a bare batched loop over the same simulator slots (as many as the
truth's rollouts use, set to saved states of μ's trajectories, tasks spread over the
train tasks): `d.ctrl[:] = ctrl; mj_step(m, d, frame_skip)` per slot and step, nothing
else, timed in the same process after the estimate. The ratio is the truth's steps per
second per worker process over the bare loop's (target ≥ 0.7). Analytic families have
no `mj_step`; their ratio is not measured. The process's CPU time is stored beside the
wall time (on a shared machine the wall time also counts other processes' load; the
workers' CPU time is not in it). Results: bench/results/estimate.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from drat_cli import discovery
from drat_cli.components import construct
from drat_cli.estimate import (
    EstimateSettings,
    compose_level,
    plan,
    run_estimate,
    write_outputs,
)
from drat_cli.truth import SettableSim

ENVS = ("point-robot-goal-params-sparse", "point-robot-params", "hopper-params")
RESULTS = Path(__file__).parent / "results" / "estimate.json"
TARGETS = (
    "td",
    "is",
    "dr",
    "drae",
    "drae,kernel=between-task",
    "drae,kernel=smoothed-ratio",
    "drae,kernel=one",
    "drae-mb",
)
DR2 = ("dr2,trace=is", "dr2,trace=retrace")


def targets() -> list[str]:
    names = list(TARGETS)
    if "dr2" in discovery.names("targets"):
        names += list(DR2)
    return names


def bare_rate(env: str, slots: int, steps: int, seed: int = 0) -> float:
    """Environment steps per second of a bare `mj_step` loop over `slots` MuJoCo slots."""
    import mujoco

    s = EstimateSettings(env=env, targets=["td"], out=Path("."), seed=seed)
    cfg = compose_level(s, 3.0, plan(s).specs[0])
    family = construct("envs", env, cfg.env)
    sim = SettableSim(family, slots)
    ids = np.asarray(family.train_ids)
    sim.set_tasks(ids[np.arange(slots) % len(ids)])
    rng = np.random.default_rng(seed)
    sim.reset(rng)
    models, datas = sim.env.models, sim.env.datas
    nstep = int(family.frame_skip)
    ctrl = family.action_to_ctrl(rng.uniform(-0.3, 0.3, size=(steps, slots, family.action_dim)))
    step = mujoco.mj_step
    t0 = time.perf_counter()
    for t in range(steps):
        c = ctrl[t]
        for i, (m, d) in enumerate(zip(models, datas, strict=True)):
            d.ctrl[:] = c[i]
            step(m, d, nstep)
    return slots * steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--quick", action="store_true", help="4 pairs, mismatch 0 and 3")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--workers", type=int, default=2, help="drat estimate --workers")
    args = parser.parse_args()
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for env in args.envs.split(","):
        pairs = 4 if args.quick else args.pairs
        mismatch = (0.0, 3.0) if args.quick else (0.0, 1.0, 2.0, 3.0)
        s = EstimateSettings(
            env=env,
            targets=targets(),
            out=Path("/tmp") / f"bench-estimate-{env}",
            pairs=pairs,
            mismatch=mismatch,
            workers=args.workers,
        )
        t0, c0 = time.perf_counter(), time.process_time()
        result = run_estimate(plan(s), lambda what, done, total: None)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        write_outputs(result, s.out)  # the estimate itself: its table, JSON and figure
        truths = [lv["truth"] for lv in result["levels"]]
        pilots = [t.get("pilot", {}) for t in truths]
        truth_s = sum(t["seconds"] for t in truths) + sum(p.get("seconds", 0) for p in pilots)
        steps = sum(t["env_steps"] for t in truths) + sum(p.get("env_steps", 0) for p in pilots)
        row = {
            "targets": result["targets"],
            "pairs": pairs,
            "workers": args.workers,
            "mismatch": list(mismatch),
            "etas": result["etas"],
            "wall_s": wall,
            "cpu_s": cpu,  # this process's CPU time: what the machine's other load leaves out
            "truth_rollout_s": truth_s,  # the pilots' rollouts included
            "truth_env_steps": steps,
            "truth_env_steps_per_s": steps / truth_s if truth_s else None,
            "k": [lv["truth"]["k"] for lv in result["levels"]],
            "q_se_over_spread": [lv["truth"]["q_se_rms_over_spread"] for lv in result["levels"]],
        }
        if "mujoco" in construct("envs", env).backends and not hasattr(
            discovery.load("envs", env), "analytic_step"
        ):
            bare = bare_rate(env, slots=int(result["levels"][-1]["truth"]["slots"]), steps=20)
            row["bare_mj_step_env_steps_per_s"] = bare
            # per process: the bare loop runs in one, the truth's rollouts in `workers`
            row["ratio_to_bare"] = row["truth_env_steps_per_s"] / args.workers / bare
        results[env] = row
        print(env, {k: v for k, v in row.items() if k != "targets"}, flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
