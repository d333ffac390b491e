"""Oyster's 2-D point robots with closed-form dynamics: s' = s + 0.1 * clip(a, -1, 1).

Actions are normalised to [-1, 1] and scaled to oyster's ±0.1 box (its NormalizedBoxEnv).
The reward is read at the new state, as in oyster: r = -||s' - g||.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from drat_cli.api import AnalyticFamily, TaskSet
from drat_cli.envs.common import FamilyConfig, TaskFamilyBase, XYGoalRewards

MAX_STEP = 0.1


@dataclass
class PointRobotConfig(FamilyConfig):
    name: str = "point-robot"


@dataclass
class SparsePointRobotConfig(FamilyConfig):
    name: str = "sparse-point-robot"
    goal_radius: float = 0.2

    RANGES: ClassVar[dict[str, str]] = {"goal_radius": "> 0"}


def goal_distance(goals: np.ndarray, state: np.ndarray) -> np.ndarray:
    diff = state[..., :2] - goals
    return np.sqrt(np.sum(diff * diff, axis=-1))


class PointRobot(XYGoalRewards, TaskFamilyBase):
    """Dense point robot: goals and starts uniform in [-1, 1]^2, horizon 20."""

    Config: ClassVar[type] = PointRobotConfig
    name = "point-robot"
    backends: tuple[str, ...] = ("analytic",)
    sparse = False
    shared_reward = False
    obs_dim = state_dim = action_dim = 2
    max_path_length = 20

    def sample_task_set(self, n: int, rng: np.random.Generator) -> TaskSet:
        return TaskSet(goals=rng.uniform(-1.0, 1.0, size=(n, 2)))

    # -- analytic dynamics (used by the `analytic` backend) -----------------------------
    def initial_state(self, task_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(len(task_ids), 2))

    def analytic_step(
        self, task_ids: np.ndarray, state: np.ndarray, action: np.ndarray
    ) -> np.ndarray:
        return state + MAX_STEP * np.clip(action, -1.0, 1.0)

    def observe(self, state: np.ndarray) -> np.ndarray:
        return state.copy()

    # -- rewards ----------------------------------------------------------------------
    def reward_for_goals(self, goals, state, action, next_state, dense: bool = False):
        return -goal_distance(goals, next_state)

    def describe(self) -> dict:
        info = super().describe()
        info.update(
            {
                "dynamics": "s' = s + 0.1 clip(a, -1, 1) (no parameters vary)",
                "goals": "uniform in [-1, 1]^2; start uniform in [-1, 1]^2",
                "reward": "-||s' - g||",
            }
        )
        return info


class SparsePointRobot(PointRobot):
    """Sparse point robot: start at 0, goals on the unit half circle, reward 1 - d within 0.2."""

    Config = SparsePointRobotConfig
    name = "sparse-point-robot"
    sparse = True

    def sample_task_set(self, n: int, rng: np.random.Generator) -> TaskSet:
        angles = np.linspace(0.0, np.pi, n)
        rng.shuffle(angles)
        return TaskSet(goals=np.stack([np.cos(angles), np.sin(angles)], axis=-1))

    def initial_state(self, task_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.zeros((len(task_ids), 2))

    def reward_for_goals(self, goals, state, action, next_state, dense: bool = False):
        d = goal_distance(goals, next_state)
        if dense:
            return -d
        return np.where(d <= self.goal_radius, 1.0 - d, 0.0)

    def describe(self) -> dict:
        info = super().describe()
        info.update(
            {
                "goals": "on the unit half circle (angles evenly spaced in [0, pi], shuffled); "
                "start at the origin",
                "reward": f"1 - d if d <= {self.cfg.goal_radius} else 0 (d = ||s' - g||); "
                "dense: -d",
            }
        )
        return info


# mypy checks these built-ins against the protocol in drat_cli.api (`make lint` fails on a drift)
_: tuple[type[AnalyticFamily], ...] = (PointRobot, SparsePointRobot)
