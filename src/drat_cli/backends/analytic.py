"""The `analytic` backend: families whose dynamics are closed-form numpy functions."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from drat_cli.api import AnalyticFamily, Backend, StepOut


@dataclass
class AnalyticConfig:
    pass


class AnalyticVecEnv:
    """All slots stepped by one vectorised call of the family's `analytic_step`."""

    def __init__(self, family, n_slots: int) -> None:
        self.family = family
        self.n = int(n_slots)
        self.task_ids = np.zeros(self.n, dtype=np.int64)
        self.state = np.zeros((self.n, family.state_dim))

    def set_tasks(self, task_ids: np.ndarray) -> None:
        task_ids = np.asarray(task_ids, dtype=np.int64)
        if task_ids.shape != (self.n,):
            raise ValueError(f"set_tasks needs {self.n} task ids, got shape {task_ids.shape}")
        self.task_ids = task_ids.copy()

    def reset(self, rng: np.random.Generator, slots: np.ndarray | None = None):
        slots = np.arange(self.n) if slots is None else np.asarray(slots)
        if len(slots):
            self.state[slots] = self.family.initial_state(self.task_ids[slots], rng)
        return self.family.observe(self.state), self.state.copy()

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepOut:
        """All slots: the closed-form step is one vectorised call either way."""
        actions = np.asarray(actions, dtype=np.float64)
        next_state = self.family.analytic_step(self.task_ids, self.state, actions)
        reward = self.family.reward(self.task_ids, self.state, actions, next_state)
        dense = (
            self.family.reward(self.task_ids, self.state, actions, next_state, dense=True)
            if self.family.sparse
            else reward
        )
        self.state = next_state
        return StepOut(
            obs=self.family.observe(next_state),
            state=next_state.copy(),
            reward=reward,
            dense_reward=dense,
            terminated=self.family.terminated(next_state),
        )


class AnalyticBackend:
    Config: ClassVar[type] = AnalyticConfig
    name = "analytic"
    family_protocol: ClassVar[type | None] = AnalyticFamily  # what a family must implement here

    def __init__(self, cfg: AnalyticConfig | None = None) -> None:
        self.cfg = cfg or AnalyticConfig()

    def make(self, family, n_slots: int) -> AnalyticVecEnv:
        if not hasattr(family, "analytic_step"):
            raise ValueError(
                f"env {family.name!r} has no closed-form dynamics, so the analytic backend "
                f"cannot run it; its backends: {', '.join(family.backends)}."
            )
        return AnalyticVecEnv(family, n_slots)


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Backend] = AnalyticBackend
