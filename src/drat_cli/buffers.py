"""Per-task replay buffers as preallocated tensors `[n_tasks, capacity, ...]`.

One tensor per field for all tasks lets a meta-batch of `B` tasks × `b` transitions be
drawn with a single gather. Storage grows by doubling up to `max_size` transitions per
task, then becomes a ring. Every transition carries what sample transfer needs (SPEC §3):
its step index, trajectory id and the behaviour policy's log-probability.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

INITIAL_CAPACITY = 1024


def transition_fields(obs_dim: int, state_dim: int, action_dim: int) -> dict[str, tuple]:
    """Field name → (per-transition shape, dtype)."""
    f32 = torch.float32
    return {
        "obs": ((obs_dim,), f32),
        "action": ((action_dim,), f32),
        "pre_tanh_action": ((action_dim,), f32),
        "next_obs": ((obs_dim,), f32),
        "state": ((state_dim,), torch.float64),
        "next_state": ((state_dim,), torch.float64),
        "reward": ((), f32),
        "dense_reward": ((), f32),
        "terminal": ((), torch.bool),
        "behaviour_logp": ((), f32),
        "step": ((), torch.int32),
        "traj_id": ((), torch.int64),
    }


class TaskBuffers:
    """Replay storage for `n_tasks` tasks; `size[k]` transitions are valid for task k."""

    def __init__(self, n_tasks: int, fields: Mapping[str, tuple], max_size: int) -> None:
        self.n_tasks = int(n_tasks)
        self.fields = dict(fields)
        self.max_size = int(max_size)
        self.capacity = min(INITIAL_CAPACITY, self.max_size)
        self.data = {
            name: torch.zeros((self.n_tasks, self.capacity, *shape), dtype=dtype)
            for name, (shape, dtype) in self.fields.items()
        }
        self.size = np.zeros(self.n_tasks, dtype=np.int64)
        self.ptr = np.zeros(self.n_tasks, dtype=np.int64)
        self.next_traj_id = 0

    def _grow(self, needed: int) -> None:
        new_cap = self.capacity
        while new_cap < needed and new_cap < self.max_size:
            new_cap = min(2 * new_cap, self.max_size)
        if new_cap == self.capacity:
            return
        for name, old in self.data.items():
            shape, dtype = self.fields[name]
            new = torch.zeros((self.n_tasks, new_cap, *shape), dtype=dtype)
            new[:, : self.capacity] = old
            self.data[name] = new
        self.capacity = new_cap

    def add_path(self, task: int, path: Mapping[str, np.ndarray | torch.Tensor]) -> None:
        """Append one trajectory (arrays `[L, ...]`) to task `task`; assigns its trajectory id."""
        length = int(len(path["obs"]))
        if length == 0:
            return
        if length > self.max_size:
            raise ValueError(f"a path of {length} steps does not fit max_size {self.max_size}")
        self._grow(int(self.ptr[task]) + length)
        start = int(self.ptr[task])
        idx = (start + np.arange(length)) % self.capacity
        idx_t = torch.from_numpy(idx)
        for name, tensor in self.data.items():
            if name == "traj_id":
                tensor[task, idx_t] = self.next_traj_id
                continue
            value = path[name]
            if not isinstance(value, torch.Tensor):
                value = torch.from_numpy(np.asarray(value))
            tensor[task, idx_t] = value.to(tensor.dtype).reshape(length, *tensor.shape[2:])
        self.next_traj_id += 1
        self.ptr[task] = (
            (start + length) % self.max_size if self.capacity == self.max_size else (start + length)
        )
        self.size[task] = min(int(self.size[task]) + length, self.max_size)

    def clear(self, task: int) -> None:
        self.size[task] = 0
        self.ptr[task] = 0

    def sample(
        self,
        task_ids: np.ndarray,
        batch_size: int,
        generator: torch.Generator,
        names: tuple[str, ...] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Uniform sample with replacement: `[len(task_ids), batch_size, ...]` per field."""
        task_ids = np.asarray(task_ids)
        sizes = self.size[task_ids]
        if np.any(sizes == 0):
            empty = sorted(set(task_ids[sizes == 0].tolist()))
            raise RuntimeError(f"cannot sample from empty buffers of tasks {empty}")
        u = torch.rand((len(task_ids), batch_size), generator=generator, dtype=torch.float64)
        idx = (u * torch.from_numpy(sizes)[:, None]).long()
        rows = torch.from_numpy(task_ids).long()[:, None]
        names = names or tuple(self.data)
        return {name: self.data[name][rows, idx] for name in names}

    def task_view(self, task: int) -> dict[str, torch.Tensor]:
        """The valid transitions of one task, oldest first."""
        n = int(self.size[task])
        if n < self.capacity or int(self.ptr[task]) == 0:
            return {name: t[task, :n] for name, t in self.data.items()}
        order = torch.from_numpy((int(self.ptr[task]) + np.arange(n)) % self.capacity)
        return {name: t[task, order] for name, t in self.data.items()}

    # -- checkpointing ----------------------------------------------------------------
    def state_dict(self) -> dict:
        used = int(self.size.max()) if self.n_tasks else 0
        used = max(used, int(self.ptr.max()) if self.n_tasks else 0)
        used = min(used, self.capacity)
        return {
            "capacity": self.capacity,
            "size": torch.from_numpy(self.size.copy()),
            "ptr": torch.from_numpy(self.ptr.copy()),
            "next_traj_id": self.next_traj_id,
            "data": {name: t[:, :used].clone() for name, t in self.data.items()},
        }

    def load_state_dict(self, state: Mapping) -> None:
        self.capacity = INITIAL_CAPACITY
        self.capacity = min(self.capacity, self.max_size)
        self.data = {
            name: torch.zeros((self.n_tasks, self.capacity, *shape), dtype=dtype)
            for name, (shape, dtype) in self.fields.items()
        }
        self._grow(int(state["capacity"]))
        for name, saved in state["data"].items():
            self.data[name][:, : saved.shape[1]] = saved
        self.size = state["size"].numpy().copy()
        self.ptr = state["ptr"].numpy().copy()
        self.next_traj_id = int(state["next_traj_id"])
