"""Two hand-written policies that bracket the learning curves of docs/results.md.

    .venv/bin/python bench/reference_policies.py     # writes bench/results/reference_policies.json
    .venv/bin/python bench/reference_policies.py --sweep-dir SWEEP   # + SWEEP/references.json,
                                                     # which `drat plot SWEEP` draws as lines

On the test tasks of the point-robot families under a preset (default `cpu`): standing
still (all-zero actions) and a goal-aware P-controller on position and velocity,
a = clip(3 (g - xy) - v, -1, 1). Neither adapts, so one trajectory per task is the
whole evaluation; the P-controller is told the goal, which no agent is. On hopper-params
(no goals) only standing still; a trajectory's return stops at its termination. The
controllers live in `drat_cli.reference_policies` (`drat estimate` uses them too).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from drat_cli import discovery
from drat_cli.compose import compose
from drat_cli.reference_policies import p_controller, zero_policy

ENVS = ("point-robot-params", "point-robot-goal-params-sparse", "hopper-params")
GOAL_ENVS = ENVS[:2]  # the families the P-controller is defined for
RESULTS = Path(__file__).parent / "results" / "reference_policies.json"


def rollout_returns(family, backend, policy, seed: int) -> np.ndarray:
    """One trajectory of `policy(goals, state)` on every test task; returns per task."""
    ids = np.asarray(family.test_ids)
    env = backend.make(family, len(ids))
    env.set_tasks(ids)
    _, state = env.reset(np.random.default_rng(seed))
    goals = family.tasks.goals[ids]
    total = np.zeros(len(ids))
    alive = np.ones(len(ids), dtype=bool)
    for _ in range(family.max_path_length):
        out = env.step(policy(goals, state, int(family.action_dim)))
        total += np.where(alive, out.reward, 0.0)
        alive &= ~np.asarray(out.terminated, dtype=bool)
        state = out.state
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sweep-dir", type=Path, action="append", default=[])
    args = parser.parse_args()
    results = {}
    for name in ENVS:
        cfg = compose(name, "pearl", "none", "td", preset=args.preset)
        family = discovery.load("envs", name)(cfg.env)
        backend = discovery.load("backends", family.backends[0])()
        row = {}
        policies = [("zero_actions", zero_policy)]
        if name in GOAL_ENVS:
            policies.append(("p_controller", p_controller))
        for label, policy in policies:
            r = rollout_returns(family, backend, policy, args.seed)
            row[label] = {"mean": float(r.mean()), "std": float(r.std())}
        results[name] = {"preset": args.preset, "n_test_tasks": len(family.test_ids), **row}
        print(name, {k: round(v["mean"], 2) for k, v in row.items()})
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    labels = {"zero_actions": "standing still", "p_controller": "P-controller (told the goal)"}
    lines = {
        name: {labels[k]: v["mean"] for k, v in row.items() if k in labels}
        for name, row in results.items()
    }
    for sweep in args.sweep_dir:
        path = sweep / "references.json"
        path.write_text(json.dumps(lines, indent=2) + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
