"""PEARL's critic as relabelers see it (the CriticView protocol of api.py): utilities of
trajectories under tasks, start states and own-task context, all without gradient."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class PearlCriticView:
    def __init__(self, base: Any) -> None:
        self.base = base

    @torch.no_grad()
    def utility(self, obs, action, reward, next_obs, mask, start_obs) -> np.ndarray:
        """mean_s0 min(Q1, Q2)(s0, a ~ π(·|s0, z), z), z ~ q(z | context), per candidate."""
        agent = self.base.agent
        f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
        ctx = agent.context_rows(f(obs), f(action), f(reward), f(next_obs))
        z = agent.sample_z(ctx, torch.as_tensor(np.asarray(mask, dtype=bool)), self.base.gen)
        s0 = f(start_obs)
        k, s = s0.shape[:2]
        zz = z[:, None, :].expand(k, s, z.shape[-1]).reshape(k * s, -1)
        s0 = s0.reshape(k * s, -1)
        a, _, _, _, _ = agent.policy(torch.cat([s0, zz], -1), self.base.gen)
        q = agent.qf(torch.cat([s0, a, zz], -1)).min(0).values
        return q.view(k, s).mean(-1).numpy().astype(np.float64)

    def start_obs(self, task_ids, n: int) -> np.ndarray:
        """n start observations (step 0 of stored trajectories) per task, with replacement."""
        base = self.base
        out = np.zeros((len(task_ids), n, base.family.obs_dim), dtype=np.float32)
        for i, task in enumerate(np.asarray(task_ids)):
            view = base.replay.task_view(int(task))
            starts = view["obs"][view["step"] == 0]
            if len(starts) == 0:
                starts = view["obs"]
            pick = base.rng.integers(0, len(starts), size=n)
            out[i] = starts[torch.from_numpy(pick)].numpy()
        return out

    def own_context(self, task_ids, n: int) -> dict[str, np.ndarray]:
        b = self.base.encoder_buffer.sample(
            np.asarray(task_ids),
            int(n),
            self.base.gen,
            names=("obs", "action", "reward", "next_obs"),
        )
        return {k: v.numpy() for k, v in b.items()}
