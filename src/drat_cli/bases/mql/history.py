"""MQL's batches with their history windows, read out of the one trajectory store.

The reference code stores every transition together with its two history windows, H
copies of each step. Here a transition is stored once (`TaskBuffers`, plus its step index
in its trajectory), and the windows are gathered when a batch is drawn: for a transition
at step t of its trajectory, one gather of the H + 1 entries t − H … t, each entry the
(action, reward, observation) of that step; entries before the trajectory's first step are
zeros. The context window is entries t − H … t − 1 (what the policy saw when it chose
a_t), the target window t − H + 1 … t (what it sees at s_{t+1}): the same window one step
later.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from drat_cli.buffers import FieldSpec, TaskBuffers

STORED = ("obs", "action", "reward", "next_obs", "terminal", "step")


def store_fields(obs_dim: int, action_dim: int) -> dict[str, FieldSpec]:
    """What MQL stores per transition (no simulator states: it never relabels)."""
    f32 = torch.float32
    return {
        "obs": ((obs_dim,), f32),
        "action": ((action_dim,), f32),
        "reward": ((), f32),
        "next_obs": ((obs_dim,), f32),
        "terminal": ((), torch.bool),
        "step": ((), torch.int32),  # t of the transition in its trajectory
    }


@dataclass
class Batch:
    """`n` transitions with their windows `[n, H, A + 1 + O]` (tensors, float32)."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminal: torch.Tensor  # bool
    history: torch.Tensor  # context window: steps t − H … t − 1
    next_history: torch.Tensor  # target window: steps t − H + 1 … t

    def __len__(self) -> int:
        return int(self.obs.shape[0])


def entry(action: torch.Tensor, reward: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """One history entry per step: [a, r, o] (the reference code's order)."""
    return torch.cat([action, reward.unsqueeze(-1), obs], -1)


def gather(
    store: TaskBuffers, task_ids: np.ndarray, offsets: torch.Tensor, history_length: int
) -> Batch:
    """The transitions at `offsets[n]` (arrival order within each of `task_ids[n]`, see
    `TaskBuffers.stream_positions`) with their windows."""
    H = int(history_length)
    rows, cols = store.stream_positions(task_ids, offsets)
    d = store.data
    step = d["step"][rows, cols].long()
    k = torch.arange(H, -1, -1)  # entries t − H … t
    # an entry exists when it is in the trajectory and still stored (a ring may have
    # overwritten a trajectory's beginning)
    ok = k[None, :] <= torch.minimum(step, offsets)[:, None]
    back = (offsets[:, None] - k[None, :]).clamp(min=0)
    wr, wc = store.stream_positions(task_ids, back)
    window = entry(d["action"][wr, wc], d["reward"][wr, wc], d["obs"][wr, wc])
    window = torch.where(ok[..., None], window, torch.zeros((), dtype=window.dtype))
    return Batch(
        obs=d["obs"][rows, cols],
        action=d["action"][rows, cols],
        reward=d["reward"][rows, cols],
        next_obs=d["next_obs"][rows, cols],
        terminal=d["terminal"][rows, cols],
        history=window[:, :H],
        next_history=window[:, 1:],
    )


def draw_pooled(
    store: TaskBuffers,
    task_ids: np.ndarray,
    n: int,
    generator: torch.Generator,
    history_length: int,
) -> Batch:
    """`n` transitions uniformly from the pooled data of `task_ids` (MQL trains on one
    multi-task buffer, every stored transition equally likely)."""
    task_ids = np.asarray(task_ids, dtype=np.int64)
    sizes = torch.from_numpy(store.size[task_ids])
    total = int(sizes.sum())
    if total == 0:
        raise RuntimeError("cannot draw a batch from empty buffers")
    u = torch.rand(int(n), generator=generator, dtype=torch.float64)
    flat = (u * total).long().clamp(max=total - 1)
    ends = torch.cumsum(sizes, 0)
    which = torch.searchsorted(ends, flat, right=True)
    offsets = flat - (ends[which] - sizes[which])
    return gather(store, task_ids[which.numpy()], offsets, history_length)


def draw_recent(
    store: TaskBuffers,
    task_ids: np.ndarray,
    per_task: int,
    recent: int,
    generator: torch.Generator,
    history_length: int,
) -> Batch:
    """`per_task` transitions (with replacement) from each task's `recent` newest ones: the
    reference's per-task snapshot buffers, which hold the newest `snapshot_size`."""
    task_ids = np.asarray(task_ids, dtype=np.int64)
    sizes = torch.from_numpy(store.size[task_ids])
    span = sizes.clamp(max=int(recent))
    u = torch.rand((len(task_ids), int(per_task)), generator=generator, dtype=torch.float64)
    offsets = (sizes - span)[:, None] + (u * span[:, None]).long()
    ids = np.repeat(task_ids, int(per_task))
    return gather(store, ids, offsets.reshape(-1), history_length)


def draw_all(store: TaskBuffers, task: int, history_length: int) -> Batch:
    """Every stored transition of `task`, oldest first."""
    n = int(store.size[task])
    return gather(store, np.full(n, task, dtype=np.int64), torch.arange(n), history_length)


def draw_task(
    store: TaskBuffers, task: int, n: int, generator: torch.Generator, history_length: int
) -> Batch:
    """`n` transitions of `task` uniformly, with replacement."""
    size = int(store.size[task])
    u = torch.rand(int(n), generator=generator, dtype=torch.float64)
    offsets = (u * size).long().clamp(max=size - 1)
    return gather(store, np.full(int(n), task, dtype=np.int64), offsets, history_length)
