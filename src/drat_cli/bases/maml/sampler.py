"""MAML's collection: every task of a meta-batch and all its episodes stepped together.

Slot `k · R + r` of one VecEnv runs episode r of task k; each step is one batched policy
forward over the tasks' (different) parameters `[K, P]` (policy.distribution's batched
layers) and one batched env call; slots whose episode ended are not simulated. Each slot
runs one episode from its reset to a terminal state or the horizon, so the rollouts come
back as padded arrays `[K, R, T, ...]` with a valid mask, ready for the losses. The
forward runs where θ lives (`run.device`); observations go there and actions come back to
the host, where the simulator is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from drat_cli.api import VecEnv
from drat_cli.bases.maml.policy import PolicySpec, sample


@dataclass
class Rollouts:
    """K tasks × R episodes, padded to T steps; `valid[K, R, T]` marks the steps taken."""

    task_ids: np.ndarray  # [K]
    data: dict[str, np.ndarray]  # obs, action (clipped, as stepped), raw_action, next_obs,
    # state, next_state, reward, dense_reward, terminal, logp: [K, R, T, ...]
    valid: np.ndarray  # [K, R, T] bool
    length: np.ndarray  # [K, R]

    @property
    def steps(self) -> int:
        return int(self.length.sum())

    def returns(self, key: str = "reward") -> np.ndarray:
        """Undiscounted return of every episode `[K, R]`."""
        return np.where(self.valid, self.data[key], 0.0).sum(-1)

    def path(self, k: int, r: int) -> dict[str, np.ndarray]:
        """Episode r of task k as a trajectory for `TaskBuffers.add_path` (the store's field
        names: the unclipped action goes to `pre_tanh_action`, its log-probability to
        `behaviour_logp`)."""
        n = int(self.length[k, r])
        d = {name: v[k, r, :n] for name, v in self.data.items()}
        d["pre_tanh_action"] = d.pop("raw_action")
        d["behaviour_logp"] = d.pop("logp")
        return d


def collect(
    env: VecEnv,
    spec: PolicySpec,
    theta: torch.Tensor,
    task_ids: np.ndarray,
    episodes: int,
    horizon: int,
    rng: np.random.Generator,
    generator: torch.Generator,
) -> Rollouts:
    """`episodes` episodes of every task in `task_ids` (K), task k acting with `theta[k]`
    (`[K, P]`) or all with one `theta` `[P]`."""
    task_ids = np.asarray(task_ids, dtype=np.int64)
    k, r, n = len(task_ids), int(episodes), env.n
    used = k * r
    if used > n:
        raise ValueError(f"{k} tasks × {r} episodes need {used} environment slots, have {n}")
    slot_tasks = np.zeros(n, dtype=np.int64)
    slot_tasks[:used] = np.repeat(task_ids, r)
    env.set_tasks(slot_tasks)
    obs, state = env.reset(rng)  # every slot (a VecEnv steps only reset slots); idle ones wait
    obs_dim, act_dim, state_dim = obs.shape[-1], spec.action_dim, state.shape[-1]
    T = int(horizon)
    buf: dict[str, np.ndarray] = {
        "obs": np.zeros((used, T, obs_dim), np.float32),
        "action": np.zeros((used, T, act_dim), np.float32),
        "raw_action": np.zeros((used, T, act_dim), np.float32),
        "next_obs": np.zeros((used, T, obs_dim), np.float32),
        "state": np.zeros((used, T, state_dim)),
        "next_state": np.zeros((used, T, state_dim)),
        "reward": np.zeros((used, T), np.float32),
        "dense_reward": np.zeros((used, T), np.float32),
        "terminal": np.zeros((used, T), bool),
        "logp": np.zeros((used, T), np.float32),
    }
    valid = np.zeros((used, T), bool)
    alive = np.zeros(n, dtype=bool)
    alive[:used] = True
    actions = np.zeros((n, act_dim))
    theta = theta.detach().float()
    dev = theta.device
    for t in range(T):
        live = alive[:used]
        if not live.any():
            break
        o = torch.from_numpy(np.ascontiguousarray(obs[:used], dtype=np.float32)).to(dev)
        if theta.dim() == 2:
            o = o.view(k, r, obs_dim)
        raw, logp = (x.cpu() for x in sample(spec, theta, o, generator))
        raw_np = raw.reshape(used, act_dim).numpy()
        clipped = np.clip(raw_np, -1.0, 1.0)
        actions[:used] = clipped
        out = env.step(actions, alive)
        buf["obs"][live, t] = obs[:used][live]
        buf["action"][live, t] = clipped[live]
        buf["raw_action"][live, t] = raw_np[live]
        buf["next_obs"][live, t] = out.obs[:used][live]
        buf["state"][live, t] = state[:used][live]
        buf["next_state"][live, t] = out.state[:used][live]
        buf["reward"][live, t] = out.reward[:used][live]
        buf["dense_reward"][live, t] = out.dense_reward[:used][live]
        buf["terminal"][live, t] = out.terminated[:used][live]
        buf["logp"][live, t] = logp.reshape(used).numpy()[live]
        valid[live, t] = True
        alive[:used] &= ~np.asarray(out.terminated[:used], dtype=bool)
        obs, state = out.obs, out.state
    shape = (k, r, T)
    data = {name: v.reshape(*shape, *v.shape[2:]) for name, v in buf.items()}
    valid = valid.reshape(shape)
    return Rollouts(task_ids=task_ids, data=data, valid=valid, length=valid.sum(-1))
