"""MQL's collection: one episode per environment slot, all slots stepped together.

Each step is one batched actor forward over the slots' observations and histories (the
previous H (action, reward, observation) entries of the slot's own episode, zeros before
its start: the window `history.gather` reads back out of the store) and one env call;
slots whose episode ended are not simulated. Actions: `random` (uniform in [-1, 1], the
reference code's initial collection), `explore` (the actor plus N(0, expl_noise²), clipped)
or `deterministic` (evaluation and the adaptation snapshot). The actor and the histories
are on the actor's device (`run.device`); actions come back to the host, where the
simulator is, and the exploration noise is drawn there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from drat_cli.api import VecEnv
from drat_cli.bases.mql.networks import Actor

MODES = ("random", "explore", "deterministic")


@dataclass
class Rollout:
    """K episodes padded to T steps; `valid[K, T]` marks the steps taken."""

    task_ids: np.ndarray  # [K]
    data: dict[str, np.ndarray]  # obs, action, reward, next_obs, terminal, step: [K, T, ...]
    valid: np.ndarray
    length: np.ndarray  # [K]

    @property
    def steps(self) -> int:
        return int(self.length.sum())

    def returns(self) -> np.ndarray:
        return np.where(self.valid, self.data["reward"], 0.0).sum(-1)

    def path(self, k: int) -> dict[str, np.ndarray]:
        n = int(self.length[k])
        return {name: v[k, :n] for name, v in self.data.items()}


def rollout(
    env: VecEnv,
    actor: Actor | None,
    task_ids: np.ndarray,
    horizon: int,
    history_length: int,
    action_dim: int,
    mode: str,
    rng: np.random.Generator,
    expl_noise: float = 0.0,
) -> Rollout:
    """One episode (at most `horizon` steps) for each of `task_ids` in slots 0 … K − 1."""
    if mode not in MODES:
        raise ValueError(f"unknown collection mode {mode!r}; valid modes: {', '.join(MODES)}")
    task_ids = np.asarray(task_ids, dtype=np.int64)
    k, n, H, T = len(task_ids), env.n, int(history_length), int(horizon)
    if k > n:
        raise ValueError(f"{k} tasks for {n} environment slots")
    slot_tasks = np.zeros(n, dtype=np.int64)
    slot_tasks[:k] = task_ids
    env.set_tasks(slot_tasks)
    obs, _ = env.reset(rng)
    obs_dim = obs.shape[-1]
    act_dim = int(action_dim)
    buf = {
        "obs": np.zeros((k, T, obs_dim), np.float32),
        "action": np.zeros((k, T, act_dim), np.float32),
        "reward": np.zeros((k, T), np.float32),
        "next_obs": np.zeros((k, T, obs_dim), np.float32),
        "terminal": np.zeros((k, T), bool),
        "step": np.zeros((k, T), np.int32),
    }
    valid = np.zeros((k, T), bool)
    alive = np.zeros(n, dtype=bool)
    alive[:k] = True
    dev = torch.device("cpu") if actor is None else next(actor.parameters()).device
    hist = torch.zeros((k, H, act_dim + 1 + obs_dim), device=dev)
    actions = np.zeros((n, act_dim))
    for t in range(T):
        live = alive[:k]
        if not live.any():
            break
        o = np.asarray(obs[:k], dtype=np.float32)
        if mode == "random":
            a = rng.uniform(-1.0, 1.0, size=(k, act_dim))
        else:
            assert actor is not None
            with torch.no_grad():
                a = actor(torch.from_numpy(o).to(dev), hist).cpu().numpy().astype(np.float64)
            if mode == "explore" and expl_noise > 0:
                a = np.clip(a + rng.normal(0.0, expl_noise, size=a.shape), -1.0, 1.0)
        actions[:k] = a
        out = env.step(actions, alive)
        r = np.asarray(out.reward[:k], dtype=np.float32)
        buf["obs"][live, t] = o[live]
        buf["action"][live, t] = a[live]
        buf["reward"][live, t] = r[live]
        buf["next_obs"][live, t] = out.obs[:k][live]
        buf["terminal"][live, t] = out.terminated[:k][live]
        buf["step"][live, t] = t
        valid[live, t] = True
        # the newest entry last: (a_t, r_t, o_t), as history.entry orders it
        new = torch.from_numpy(np.concatenate([a, r[:, None], o], -1).astype(np.float32)).to(dev)
        hist = torch.cat([hist[:, 1:], new[:, None]], 1)
        alive[:k] &= ~np.asarray(out.terminated[:k], dtype=bool)
        obs = out.obs
    return Rollout(task_ids, buf, valid, valid.sum(-1))
