"""How much of a PEARL critic's bias against the truth is SAC's entropy term?

    .venv/bin/python bench/soft_value_check.py CHECKPOINT [--tasks 8] [--states 4] [--rollouts 4]

PEARL's V is trained towards min Q − log π, so it estimates the soft value
E[Σ_t γ^t (scale · r_t − log π(a_t | s_t))]. `drat estimate --checkpoint` and the
training run's truth check (`run.diagnose_every`) roll out the reward alone. This script
measures the difference at `--states` replay states of each of `--tasks` train tasks of a
PEARL checkpoint (latest.pt, with its buffers), under each task's latent as
`drat estimate` draws it. It reports the mean V̂ and the mean Monte-Carlo value of the
checkpoint's policy (`--rollouts` rollouts a state, the critic's discount and reward
scale), once with the reward alone and once with −log π added to every step's reward.
Both use the same rollout seed.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drat_cli.estimate import load_run
from drat_cli.truth import RolloutSpec, mc_values
from drat_cli.truth_policy import CheckpointPolicy, rollout_starts


class EntropyPolicy:
    """The checkpoint's policy, remembering each step's log π for the entropy bonus."""

    uses_obs = True
    deterministic = False

    def __init__(self, policy: CheckpointPolicy) -> None:
        self.policy = policy
        self.log_pi = np.zeros(0)

    def sample(self, task_ids: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> Any:
        action, _, self.log_pi = self.policy.draw(task_ids, obs, rng)
        return action


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--tasks", type=int, default=8)
    parser.add_argument("--states", type=int, default=4)
    parser.add_argument("--rollouts", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    run = load_run(args.checkpoint, 0)
    base, family, z = run.comps.base, run.comps.family, run.z.float()
    critic = base.critic
    rng = np.random.default_rng(5)
    tasks = rng.choice(np.asarray(family.train_ids), size=args.tasks, replace=False)
    obs = critic.replay.sample(tasks, args.states, critic.gen, names=("obs",))["obs"]
    obs = obs.reshape(args.tasks * args.states, -1)
    task_ids = np.repeat(tasks, args.states)
    zz = z[torch.as_tensor(task_ids)]
    with torch.no_grad():
        v_hat = base.agent.vf(torch.cat([obs.float(), zz], -1)).double().numpy().reshape(-1)
    gamma, scale = float(critic.discount), float(critic.reward_scale)
    dense = str(critic.reward_field) == "dense_reward"
    spec = RolloutSpec(gamma, scale, dense, RolloutSpec.length_for(gamma))
    k = int(args.rollouts)
    sim, full = rollout_starts(family, task_ids, obs.double().numpy(), k, rng)
    policy = EntropyPolicy(CheckpointPolicy(base.agent, z, 7))
    plain_step = sim.step

    def soft_step(action: np.ndarray, active: np.ndarray) -> Any:
        out = plain_step(action, active)
        bonus = -policy.log_pi / scale  # mc_values multiplies every reward by `scale`
        if dense:
            out.dense_reward = np.asarray(out.dense_reward) + bonus
        else:
            out.reward = np.asarray(out.reward) + bonus
        return out

    for label, step in (("reward alone", plain_step), ("reward − log π", soft_step)):
        sim.step = step  # type: ignore[method-assign]
        res = mc_values(sim, policy, task_ids, full, k, spec, np.random.default_rng(11))
        bias = float(np.mean(v_hat - res.mean))
        print(
            f"{label:>15}: truth {res.mean.mean():7.1f}  V̂ {v_hat.mean():7.1f}  "
            f"bias {bias:7.1f} ({bias / res.mean.mean():+.2f} of the truth)"
        )
    sim.step = plain_step  # type: ignore[method-assign]


if __name__ == "__main__":
    main()
