"""`example-line`: a point on a line walking to a goal; closed-form dynamics.

A task family is a class with a `Config` dataclass (its keys under `env:`), the attributes
drat reads (sizes, horizon, backends) and a vectorised reward that works for any task id.
Subclassing drat's `TaskFamilyBase` (public API: `drat_cli.plugin`) gives the seeded,
disjoint train/test split for free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drat_cli.plugin import FamilyConfig, TaskFamilyBase, TaskSet


@dataclass
class LineConfig(FamilyConfig):
    name: str = "example-line"
    n_train_tasks: int = 12
    n_test_tasks: int = 4
    step_size: float = 0.1


class LineWorld(TaskFamilyBase):
    Config = LineConfig
    name = "example-line"
    backends = ("analytic",)  # the built-in backend for closed-form dynamics
    sparse = False
    shared_reward = False
    obs_dim = state_dim = action_dim = 1
    max_path_length = 15

    def sample_task_set(self, n: int, rng: np.random.Generator) -> TaskSet:
        return TaskSet(goals=rng.uniform(-1.0, 1.0, size=(n, 1)))

    # what the `analytic` backend calls
    def initial_state(self, task_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.zeros((len(task_ids), 1))

    def analytic_step(self, task_ids, state, action):
        return state + float(self.cfg.step_size) * np.clip(action, -1.0, 1.0)

    def observe(self, state: np.ndarray) -> np.ndarray:
        return state.copy()

    # task_ids broadcasts against state.shape[:-1]: relabelers call this for many tasks at once
    def reward(self, task_ids, state, action, next_state, dense: bool = False) -> np.ndarray:
        return -np.abs(next_state[..., 0] - self.goal_of(task_ids)[..., 0])

    def describe(self) -> dict:
        info = super().describe()
        info.update(
            {
                "dynamics": "s' = s + step_size * clip(a, -1, 1)",
                "goals": "uniform in [-1, 1]",
                "reward": "-|s' - g|",
            }
        )
        return info
