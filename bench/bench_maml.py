"""Benchmark of the maml base (docs/benchmarks.md, "The maml base's sampler"): its
sampler's env steps per second against a bare backend loop with the same batched policy
forward, and the time of one meta-gradient step.

    .venv/bin/python bench/bench_maml.py            # point-robot-params and hopper-params
    .venv/bin/python bench/bench_maml.py --quick    # a few seconds, to check that it runs

Writes bench/results/maml.json (or --out). The sampler records every field the losses and
the store need; the bare loop only steps (policy forward, clip, env.step, termination
bookkeeping). Measure on an otherwise idle machine: numbers taken under contention are
not results.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from drat_cli.bases.maml.losses import adapt
from drat_cli.bases.maml.policy import sample
from drat_cli.bases.maml.sampler import collect
from drat_cli.components import build
from drat_cli.compose import compose


def bare_loop(base, theta, tasks, episodes, rng, gen) -> int:
    """Steps of the same batched forward and env calls, nothing recorded."""
    env, spec, T = base.env, base.spec, base.horizon
    k, n = len(tasks), base.env.n
    slot_tasks = np.zeros(n, dtype=np.int64)
    slot_tasks[: k * episodes] = np.repeat(tasks, episodes)
    env.set_tasks(slot_tasks)
    obs, _ = env.reset(rng)
    alive = np.zeros(n, dtype=bool)
    alive[: k * episodes] = True
    actions = np.zeros((n, spec.action_dim))
    steps = 0
    for _ in range(T):
        if not alive.any():
            break
        o = torch.from_numpy(np.ascontiguousarray(obs[: k * episodes], dtype=np.float32))
        raw, _ = sample(spec, theta, o.view(k, episodes, -1), gen)
        actions[: k * episodes] = np.clip(raw.reshape(k * episodes, -1).numpy(), -1.0, 1.0)
        out = env.step(actions, alive)
        steps += int(alive.sum())
        alive &= ~out.terminated
        obs = out.obs
    return steps


def measure(env_name: str, quick: bool) -> dict:
    overrides = ["run.threads=1"]
    if quick:
        overrides += ["base.meta_batch=4", "base.rollouts_per_task=4", "base.ppo_epochs=1"]
    cfg = compose(env_name, "maml", "none", "td", preset="quick", overrides=overrides)
    torch.set_num_threads(1)
    base = build(cfg).base
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
    tasks = base.family.train_ids[: base.meta_batch]
    episodes = int(base.c.rollouts_per_task)
    theta = base.theta.detach().expand(len(tasks), -1).contiguous()
    repeats = 1 if quick else 5
    out: dict = {"env": env_name, "tasks": len(tasks), "episodes_per_task": episodes}
    t0, steps = time.perf_counter(), 0
    for _ in range(repeats):
        steps += bare_loop(base, theta, tasks, episodes, rng, gen)
    bare = steps / (time.perf_counter() - t0)
    t0, steps = time.perf_counter(), 0
    for _ in range(repeats):
        roll = collect(base.env, base.spec, theta, tasks, episodes, base.horizon, rng, gen)
        steps += roll.steps
    sampler = steps / (time.perf_counter() - t0)
    out.update(
        {
            "bare_steps_per_s": bare,
            "sampler_steps_per_s": sampler,
            "ratio": sampler / bare,
        }
    )
    samples, _ = base.process(roll)
    post_theta = adapt(base.spec, base.theta.detach(), [samples], 0.1, True)[-1].detach()
    post_roll = collect(base.env, base.spec, post_theta, tasks, episodes, base.horizon, rng, gen)
    post, _ = base.process(post_roll)
    t0 = time.perf_counter()
    for _ in range(repeats):
        base.outer.step([samples], post, [base.theta.detach().clone(), post_theta])
    out["meta_gradient_step_s"] = (time.perf_counter() - t0) / repeats
    out["outer"] = str(base.c.outer)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, a few seconds")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "maml.json"))
    args = parser.parse_args()
    results = {
        "quick": bool(args.quick),
        "host": platform.node(),
        "torch": torch.__version__,
        "runs": [measure(env, args.quick) for env in ("point-robot-params", "hopper-params")],
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    for r in results["runs"]:
        print(
            f"{r['env']}: sampler {r['sampler_steps_per_s']:.0f} steps/s, bare loop "
            f"{r['bare_steps_per_s']:.0f} steps/s, ratio {r['ratio']:.2f}; meta-gradient step "
            f"{r['meta_gradient_step_s'] * 1e3:.1f} ms ({r['outer']})"
        )


if __name__ == "__main__":
    main()
