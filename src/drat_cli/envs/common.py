"""What every task family shares: its config keys and the seeded, disjoint train/test split."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import TaskSet


@dataclass
class FamilyConfig:
    """Keys under `env:` common to all families (a family's Config subclasses this)."""

    name: str = ""
    backend: str = ""  # empty: the family's default backend
    n_train_tasks: int = 80
    n_test_tasks: int = 20
    task_seed: int = 1337

    # valid values, checked by drat_cli.ranges.check_ranges (subclasses add their own)
    RANGES: ClassVar[dict[str, str]] = {
        "n_train_tasks": ">= 1",
        "n_test_tasks": ">= 1",
        "task_seed": ">= 0",
    }


class TaskFamilyBase:
    """Holds the task arrays and the split; subclasses define `sample_task_set` and rewards.

    Task ids `0..n_train-1` are the train tasks and the rest the test tasks. Both sets are
    drawn together from `np.random.default_rng(task_seed)`, so they are disjoint by index and
    the same for every run with the same `task_seed` (oyster left them unseeded).
    """

    Config: ClassVar[type] = FamilyConfig
    name: str = ""
    backends: tuple[str, ...] = ("analytic",)
    sparse: bool = False
    shared_reward: bool = False
    obs_dim: int
    state_dim: int
    action_dim: int
    max_path_length: int

    def __init__(self, cfg: Any = None) -> None:
        self.cfg = cfg if cfg is not None else self.Config()
        n_train, n_test = int(self.cfg.n_train_tasks), int(self.cfg.n_test_tasks)
        if n_train < 1 or n_test < 1:
            raise ValueError(
                f"env {self.name}: n_train_tasks and n_test_tasks must be at least 1 "
                f"(got {n_train} and {n_test})."
            )
        rng = np.random.default_rng(int(self.cfg.task_seed))
        self.tasks: TaskSet = self.sample_task_set(n_train + n_test, rng)
        self.train_ids = np.arange(n_train)
        self.test_ids = np.arange(n_train, n_train + n_test)

    def sample_task_set(self, n: int, rng: np.random.Generator) -> TaskSet:
        raise NotImplementedError

    def split_ids(self, split: str) -> np.ndarray:
        if split == "train":
            return self.train_ids
        if split == "test":
            return self.test_ids
        raise ValueError(f"unknown task split {split!r}; valid splits: train, test.")

    def goal_of(self, task_ids: np.ndarray) -> np.ndarray:
        """Goals gathered for `task_ids` of any shape: `[..., goal_dim]`."""
        return self.tasks.goals[np.asarray(task_ids)]

    def terminated(self, next_state: np.ndarray) -> np.ndarray:
        return np.zeros(np.shape(next_state)[:-1], dtype=bool)

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "horizon": self.max_path_length,
            "sparse": self.sparse,
            "train/test tasks": f"{len(self.train_ids)}/{len(self.test_ids)}",
            "backends": ", ".join(self.backends),
        }


class XYGoalRewards:
    """Mixin for goal families whose goal is a position in the plane: `state[..., :2]`.

    Rewards are defined for arbitrary goals (`reward_for_goals`), and `reward` looks the
    tasks' goals up; `goal_from_state` reads the goal a state achieves, so hindsight
    relabelers (HTR) can make any reached position a goal.
    """

    goal_of: Callable[[np.ndarray], np.ndarray]  # the family's: task ids -> their goals
    cfg: Any  # the family's config (TaskFamilyBase)

    @functools.cached_property
    def goal_radius(self) -> float:
        """`cfg.goal_radius` of a sparse family, read once: the stepping reward needs it at
        every step, where a config lookup (~60 µs) costs more than the reward itself."""
        return float(self.cfg.goal_radius)

    def reward(
        self,
        task_ids: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        goals = self.goal_of(task_ids)
        return self.reward_for_goals(goals, state, action, next_state, dense)

    def reward_for_goals(
        self,
        goals: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        """Reward for goals `[..., 2]` broadcast against the transitions' leading shape."""
        raise NotImplementedError

    def goal_from_state(self, state: np.ndarray) -> np.ndarray:
        """The goal a state achieves: its xy."""
        return np.array(np.asarray(state)[..., :2], dtype=np.float64)
