"""One task of a family as a standard `gymnasium.Env`, for outside tools and env checks.

The env wraps a one-slot VecEnv of the chosen backend: `reset(seed=...)` draws the start
state from Gymnasium's seeded `np_random`, `step` returns the family's reward (sparse in
sparse families), `terminated` from the family's healthy rules, `truncated` at the
family's horizon, and `info` with the dense reward and the simulator state.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any

import gymnasium
import numpy as np


def _load_plugin(group: str, name: str) -> Any:
    found = {ep.name: ep for ep in entry_points(group=group)}
    if name not in found:
        raise ValueError(
            f"unknown {group.removeprefix('drat.')[:-1]} {name!r}; "
            f"known: {', '.join(sorted(found))}."
        )
    return found[name].load()


def resolve_family(family: Any) -> Any:
    """A family instance from an instance or a registered name (default config)."""
    if isinstance(family, str):
        return _load_plugin("drat.envs", family)()
    return family


class FamilyTaskEnv(gymnasium.Env):
    """A single task of a drat task family, stepped by a drat backend."""

    metadata = {"render_modes": []}

    def __init__(self, family: Any, task_id: int, backend: str) -> None:
        self.family = family
        self.task_id = int(task_id)
        self.backend = backend
        self.vec = _load_plugin("drat.backends", backend)().make(family, 1)
        self.vec.set_tasks(np.array([self.task_id]))
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, shape=(family.obs_dim,), dtype=np.float64
        )
        self.action_space = gymnasium.spaces.Box(
            -1.0, 1.0, shape=(family.action_dim,), dtype=np.float32
        )
        self._t = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        obs, state = self.vec.reset(self.np_random)
        self._t = 0
        return obs[0], {"state": state[0], "task_id": self.task_id}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        out = self.vec.step(np.asarray(action, dtype=np.float64).reshape(1, -1))
        self._t += 1
        info = {"dense_reward": float(out.dense_reward[0]), "state": out.state[0]}
        truncated = self._t >= self.family.max_path_length
        return out.obs[0], float(out.reward[0]), bool(out.terminated[0]), truncated, info


def make_gymnasium_env(
    family: Any, task: int = 0, split: str = "train", backend: str | None = None
) -> gymnasium.Env:
    """Task number `task` of `split` ("train" or "test") of `family` as a `gymnasium.Env`.

    `family` is a family instance or a registered name; `backend` defaults to the
    family's first backend ("mujoco" for the MuJoCo families).
    """
    fam = resolve_family(family)
    ids = fam.split_ids(split)
    if not 0 <= int(task) < len(ids):
        raise ValueError(
            f"env {fam.name}: task {task} is out of range for the {split} split ({len(ids)} tasks)."
        )
    return FamilyTaskEnv(fam, int(ids[int(task)]), backend or fam.backends[0])
