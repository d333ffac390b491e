"""The training run's cheap check against the truth (`run.diagnose_every`, docs/design.md).

Every `run.diagnose_every` iterations (0: never), where the family's simulator state can
be set (`drat_cli.truth.settable_kind`), a PEARL run takes up to `ROWS` trajectories of
the iteration's transfer set, sets task j's simulator to each one's start state (from its
observation: the point families observe their whole state, hopper and walker all but the
x position, which neither their dynamics nor their rewards read) and averages `K`
rollouts of the current policy under z_j (the critic's discount and reward scale, L steps
with γ^L ≤ 0.01). Logged (signed, positive: an overestimate):

- `diag/true_value`: the mean Monte-Carlo V_j^π at those starts, `diag/true_value_se` the
  RMS standard error of each start's mean;
- `diag/true_bias_v`: mean V̂(s_0, z_j) − V_j^π(s_0), the critic;
- `diag/true_bias_target`: mean V̂_target(s_0) − V_j^π(s_0), the value target's own
  estimate over the whole trajectory (`ValueTarget.values`; absent when it has none).

The check draws its trajectories, starts and actions from its own generators (seeded by
the run's seed and the iteration); the latents z_j come from the critic's `infer_z`, which
draws context from the base's generator, so a run with the check differs from one without
it after the first check.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

ROWS = 8  # transferred trajectories per check
K = 4  # rollouts per start state


def true_value_check(base: Any, iteration: int) -> dict[str, float]:
    """The check's diagnostics for this iteration (empty when it does not run)."""
    every = int(getattr(base.cfg.run, "diagnose_every", 0) or 0)
    if every <= 0 or iteration % every:
        return {}
    from drat_cli.truth import settable_kind

    family = base.family
    ts = base.transfer.transfer_set
    if settable_kind(family) is None or ts is None or len(ts) == 0:
        return {}
    import torch

    from drat_cli.device import to_device
    from drat_cli.transfer.windows import evaluate_windows
    from drat_cli.truth import RolloutSpec, mc_values
    from drat_cli.truth_policy import CheckpointPolicy, rollout_starts

    seed = int(base.cfg.run.seed)
    rng = np.random.default_rng([seed, int(iteration), 17])
    n = min(ROWS, len(ts))
    rows = torch.from_numpy(rng.choice(len(ts), size=n, replace=False))
    critic, transfer = base.critic, base.transfer
    dev = transfer.device
    win = to_device({name: t[rows] for name, t in ts.data.items()}, dev)
    win["w_d"] = ts.w_d[rows].to(dev)
    targets = ts.target_task[rows].numpy()
    gamma = float(critic.discount)
    with torch.no_grad():
        z = critic.infer_z(targets).to(dev)
        w = evaluate_windows(
            critic, win, z, True, ts.source_task[rows].to(dev), ts.target_task[rows].to(dev)
        )
        values = transfer.target.values(w, gamma)
    v_hat = w.v[:, 0].double().cpu().numpy()
    obs0 = win["obs"][:, 0].double().cpu().numpy()
    sim, full = rollout_starts(family, targets, obs0, K, rng)
    z_by_task = torch.zeros(len(family.tasks), z.shape[-1])
    z_by_task[torch.as_tensor(targets)] = z.float().cpu()
    policy = CheckpointPolicy(base.agent, z_by_task, seed * 1000 + int(iteration))
    dense = str(critic.reward_field) == "dense_reward"
    spec = RolloutSpec(gamma, float(critic.reward_scale), dense, RolloutSpec.length_for(gamma))
    res = mc_values(sim, policy, targets, full, K, spec, rng)
    truth = res.mean
    out = {
        "diag/true_value": float(truth.mean()),
        "diag/true_value_se": float(math.sqrt(np.mean((res.std / math.sqrt(K)) ** 2))),
        "diag/true_bias_v": float(np.mean(v_hat - truth)),
    }
    if values is not None:
        est = values[:, 0].double().cpu().numpy()
        out["diag/true_bias_target"] = float(np.mean(est - truth))
    return out
