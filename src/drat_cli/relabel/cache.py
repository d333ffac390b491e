"""The trajectory cache every relabeler keeps, and the vectorised relabelling helpers.

Relabelers see trajectories one at a time through `observe` but select over many at once,
so trajectories are stored padded in preallocated arrays `[slots, T, ...]`: a ring of the
most recent `capacity` trajectories over all tasks, and a per-task store of each task's
`per_task` most recent ones (so a task not collected on for a while still has candidates
after the ring has forgotten it). T is the longest path seen, padded up to the family's
`max_path_length` at the first `select` (the relabeler meets the family only there).
Rewards under other tasks are recomputed with one broadcast call of the family's reward
over all (trajectory, step) pairs, never per step.

Return convention: the undiscounted sum of the family's reward over a trajectory's valid
steps: the DRaT paper ranks by "the total reward" (Sec. 5.1), and it keeps the relabeler
free of a discount it would otherwise have to share with the base. (Generalized
Hindsight's code ranks by discounted return; with γ = 0.99 and horizons of 20–200 the two
order trajectories almost alike.)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from drat_cli.api import TransferBatch

# The buffer fields a trajectory needs to be transferred, with their storage dtypes.
TRAJ_FIELDS: dict[str, Any] = {
    "obs": np.float32,
    "action": np.float32,
    "pre_tanh_action": np.float32,
    "next_obs": np.float32,
    "state": np.float64,
    "next_state": np.float64,
    "reward": np.float32,
    "dense_reward": np.float32,
    "terminal": np.bool_,
    "behaviour_logp": np.float32,
}


def as_numpy(value: Any) -> np.ndarray:
    """Numpy view of an array or a (CPU) torch tensor."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


@dataclass
class Rows:
    """Gathered trajectories: `data[name]` is `[M, T, ...]`, `valid[M, T]`, `source[M]`."""

    data: dict[str, np.ndarray]
    valid: np.ndarray
    length: np.ndarray
    source: np.ndarray
    seq: np.ndarray  # arrival number (larger is more recent)

    def __len__(self) -> int:
        return int(self.length.shape[0])

    def take(self, idx: np.ndarray) -> Rows:
        idx = np.asarray(idx, dtype=np.int64)
        return Rows(
            {k: v[idx] for k, v in self.data.items()},
            self.valid[idx],
            self.length[idx],
            self.source[idx],
            self.seq[idx],
        )

    @staticmethod
    def concat(parts: list[Rows]) -> Rows:
        return Rows(
            {k: np.concatenate([p.data[k] for p in parts]) for k in parts[0].data},
            np.concatenate([p.valid for p in parts]),
            np.concatenate([p.length for p in parts]),
            np.concatenate([p.source for p in parts]),
            np.concatenate([p.seq for p in parts]),
        )


class TrajectoryStore:
    """Padded trajectories in preallocated arrays; slot `s` holds one trajectory or none.

    Arrays are allocated at the first write (when the field sizes become known) and grow
    when a longer trajectory or a slot beyond the end arrives.
    """

    def __init__(self, n_slots: int) -> None:
        self.n_slots = int(n_slots)
        self.horizon = 0
        self.data: dict[str, np.ndarray] = {}
        self.length = np.zeros(self.n_slots, dtype=np.int64)
        self.source = np.full(self.n_slots, -1, dtype=np.int64)
        self.seq = np.full(self.n_slots, -1, dtype=np.int64)

    def resize(self, n_slots: int, horizon: int, dims: Mapping[str, tuple]) -> None:
        """Grow to at least `n_slots` slots and `horizon` steps, keeping what is stored."""
        if not self.data:
            self.data = {k: np.zeros((0, 0, *dims[k]), dtype=t) for k, t in TRAJ_FIELDS.items()}
        n_slots, horizon = max(n_slots, self.n_slots), max(horizon, self.horizon)
        if next(iter(self.data.values())).shape[:2] != (n_slots, horizon):
            for key, old in self.data.items():
                new = np.zeros((n_slots, horizon, *old.shape[2:]), dtype=old.dtype)
                new[: old.shape[0], : old.shape[1]] = old
                self.data[key] = new
        grow = n_slots - len(self.length)
        if grow > 0:
            self.length = np.concatenate([self.length, np.zeros(grow, dtype=np.int64)])
            self.source = np.concatenate([self.source, np.full(grow, -1, dtype=np.int64)])
            self.seq = np.concatenate([self.seq, np.full(grow, -1, dtype=np.int64)])
        self.n_slots, self.horizon = n_slots, horizon

    def write(self, slot: int, task: int, seq: int, path: Mapping[str, np.ndarray]) -> None:
        length = int(len(path["obs"]))
        for key, value in path.items():
            self.data[key][slot, :length] = value
            self.data[key][slot, length:] = 0
        self.length[slot], self.source[slot], self.seq[slot] = length, task, seq

    def occupied(self) -> np.ndarray:
        """Slots holding a trajectory, oldest first."""
        slots = np.flatnonzero(self.length > 0)
        return slots[np.argsort(self.seq[slots], kind="stable")]

    def rows(self, slots: np.ndarray) -> Rows:
        slots = np.asarray(slots, dtype=np.int64)
        length = self.length[slots]
        valid = np.arange(self.horizon)[None, :] < length[:, None]
        return Rows(
            {k: v[slots] for k, v in self.data.items()},
            valid,
            length.copy(),
            self.source[slots].copy(),
            self.seq[slots].copy(),
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            "n_slots": self.n_slots,
            "horizon": self.horizon,
            "data": {k: torch.from_numpy(v.copy()) for k, v in self.data.items()},
            "length": torch.from_numpy(self.length.copy()),
            "source": torch.from_numpy(self.source.copy()),
            "seq": torch.from_numpy(self.seq.copy()),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.n_slots, self.horizon = int(state["n_slots"]), int(state["horizon"])
        self.data = {k: as_numpy(v).copy() for k, v in state["data"].items()}
        self.length = as_numpy(state["length"]).astype(np.int64)
        self.source = as_numpy(state["source"]).astype(np.int64)
        self.seq = as_numpy(state["seq"]).astype(np.int64)


class TrajectoryCache:
    """The most recent `capacity` trajectories over all tasks (a ring) and the most recent
    `per_task` trajectories of every task seen."""

    def __init__(self, capacity: int, per_task: int = 1) -> None:
        if int(capacity) < 1 or int(per_task) < 1:
            raise ValueError(
                f"cache_size and trajectories per task must be at least 1 "
                f"(got {capacity} and {per_task})."
            )
        self.capacity, self.per_task = int(capacity), int(per_task)
        self.ring = TrajectoryStore(self.capacity)
        self.recent = TrajectoryStore(0)
        self.task_count = np.zeros(0, dtype=np.int64)
        self.n_added = 0

    def __len__(self) -> int:
        return int(np.count_nonzero(self.ring.length))

    def add(self, task: int, path: Mapping[str, Any]) -> int:
        """Store one trajectory (buffer fields `[L, ...]`); returns its ring slot (-1: empty)."""
        missing = [k for k in TRAJ_FIELDS if k not in path]
        if missing:
            raise ValueError(f"a path given to a relabeler lacks the fields {missing}.")
        arrays = {k: as_numpy(path[k]) for k in TRAJ_FIELDS}
        length = int(arrays["obs"].shape[0])
        if length == 0:
            return -1
        task = int(task)
        dims = {k: v.shape[1:] for k, v in arrays.items()}
        horizon = max(length, self.ring.horizon)
        self.ring.resize(self.capacity, horizon, dims)
        if task >= len(self.task_count):
            self.task_count = np.concatenate(
                [self.task_count, np.zeros(task + 1 - len(self.task_count), dtype=np.int64)]
            )
        self.recent.resize(len(self.task_count) * self.per_task, horizon, dims)
        slot = self.n_added % self.capacity
        self.ring.write(slot, task, self.n_added, arrays)
        own = task * self.per_task + int(self.task_count[task]) % self.per_task
        self.recent.write(own, task, self.n_added, arrays)
        self.task_count[task] += 1
        self.n_added += 1
        return slot

    def reserve_horizon(self, horizon: int) -> None:
        """Pad storage to `horizon` steps (the family's max_path_length, known at select)."""
        if self.ring.data and horizon > self.ring.horizon:
            dims = {k: v.shape[2:] for k, v in self.ring.data.items()}
            self.ring.resize(self.capacity, horizon, dims)
            self.recent.resize(self.recent.n_slots, horizon, dims)

    def ring_slots(self) -> np.ndarray:
        """Occupied ring slots, oldest first."""
        return self.ring.occupied()

    def recent_rows(self, task_ids: np.ndarray) -> Rows:
        """Each task's most recent trajectories (tasks without data give none), newest first."""
        task_ids = np.asarray(task_ids, dtype=np.int64)
        task_ids = task_ids[task_ids < len(self.task_count)]
        slots = (task_ids[:, None] * self.per_task + np.arange(self.per_task)[None, :]).ravel()
        slots = slots[self.recent.length[slots] > 0]
        order = np.lexsort((-self.recent.seq[slots], self.recent.source[slots]))
        return self.recent.rows(slots[order])

    def state_dict(self) -> dict[str, Any]:
        return {
            "capacity": self.capacity,
            "per_task": self.per_task,
            "n_added": self.n_added,
            "task_count": torch.from_numpy(self.task_count.copy()),
            "ring": self.ring.state_dict(),
            "recent": self.recent.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if int(state["capacity"]) != self.capacity or int(state["per_task"]) != self.per_task:
            raise ValueError(
                f"relabeler cache was saved with cache_size {int(state['capacity'])} and "
                f"{int(state['per_task'])} per task; this run has {self.capacity} and "
                f"{self.per_task}."
            )
        self.n_added = int(state["n_added"])
        self.task_count = as_numpy(state["task_count"]).astype(np.int64)
        self.ring.load_state_dict(state["ring"])
        self.recent.load_state_dict(state["recent"])


# -- vectorised relabelling ---------------------------------------------------------------
def step_rewards(family: Any, task_ids: np.ndarray, rows: Rows, dense: bool = False) -> np.ndarray:
    """`[M, T]` rewards of each row's steps under `task_ids[M]`, 0 on padded steps.

    One call of `family.reward` (task ids `[M, 1]` against states `[M, T, dim]`).
    """
    ids = np.asarray(task_ids, dtype=np.int64)[:, None]
    d = rows.data
    r = family.reward(ids, d["state"], d["action"], d["next_state"], dense=dense)
    r = np.broadcast_to(np.asarray(r, dtype=np.float64), rows.valid.shape)
    return np.where(rows.valid, r, 0.0)


def reward_matrix(family: Any, task_ids: np.ndarray, rows: Rows) -> np.ndarray:
    """`[K, M, T]` family rewards of every row under every task, 0 on padded steps.

    One call of `family.reward` (task ids `[K, 1, 1]` against states `[1, M, T, dim]`).
    """
    ids = np.asarray(task_ids, dtype=np.int64)[:, None, None]
    d = rows.data
    r = family.reward(ids, d["state"][None], d["action"][None], d["next_state"][None])
    r = np.broadcast_to(np.asarray(r, dtype=np.float64), (len(ids), *rows.valid.shape))
    return np.where(rows.valid[None], r, 0.0)


def dense_rewards(family: Any, task_ids: np.ndarray, rows: Rows, reward: np.ndarray) -> np.ndarray:
    """The dense version of `reward` (already the family reward under `task_ids`).

    Dense families' dense reward is their reward (api.StepOut), so only sparse families
    pay the second call.
    """
    if not getattr(family, "sparse", False):
        return reward
    return step_rewards(family, task_ids, rows, dense=True)


def transfer_batch(
    rows: Rows,
    target_task: np.ndarray,
    reward: np.ndarray,
    dense_reward: np.ndarray,
    goal: np.ndarray | None = None,
) -> TransferBatch:
    """A TransferBatch of `rows` moved to `target_task[M]` with the given relabelled rewards."""
    d = rows.data
    return TransferBatch(
        obs=d["obs"],
        action=d["action"],
        pre_tanh_action=d["pre_tanh_action"],
        next_obs=d["next_obs"],
        state=d["state"],
        next_state=d["next_state"],
        reward=np.where(rows.valid, reward, 0.0).astype(np.float32),
        dense_reward=np.where(rows.valid, dense_reward, 0.0).astype(np.float32),
        terminal=d["terminal"] & rows.valid,
        behaviour_logp=d["behaviour_logp"],
        valid=rows.valid,
        source_task=rows.source.astype(np.int64),
        target_task=np.asarray(target_task, dtype=np.int64),
        goal=goal,
    )


def config_of(cfg: Any, config_cls: type) -> Any:
    """The plugin config: the dataclass's defaults when `cfg` is None, else `cfg` as given
    (a dataclass or an omegaconf DictConfig with the same keys)."""
    return config_cls() if cfg is None else cfg


class CachedRelabeler:
    """What every caching relabeler shares: the cache, `observe` and checkpointing."""

    Config: type
    name: str
    mode: str

    def __init__(self, cfg: Any = None, per_task: int = 1) -> None:
        self.cfg = config_of(cfg, self.Config)
        self.cache = TrajectoryCache(int(self.cfg.cache_size), per_task)

    def observe(self, task: int, path: dict[str, np.ndarray]) -> None:
        """Cache every trajectory collected on a train task."""
        self.cache.add(task, path)

    def prepare(self, family: Any) -> None:
        """Called first in every select: pad to the family's horizon so batches are `[M, T]`
        with T = max_path_length."""
        self.cache.reserve_horizon(int(family.max_path_length))

    def state_dict(self) -> dict[str, Any]:
        return {"cache": self.cache.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.cache.load_state_dict(state["cache"])
