"""Hand-written reference controllers of the families, and Gaussian policies around them.

`bench/reference_policies.py` scores the controllers on the test tasks (the lines of
docs/results.md); `drat estimate` (docs/estimate.md) uses them as its target policy π and
behaviour policy μ when it is given no checkpoint: a controller's action plus Gaussian
noise of a stated standard deviation, so that log π and log μ of any action are known.

Controllers map `(goals[n, G], state[n, state_dim])` to actions `[n, action_dim]`:

- `zero_policy`: standing still (all-zero actions), every family;
- `p_controller`: a goal-aware P-controller on position and velocity,
  a = clip(3 (g − xy) − v, −1, 1), for the MuJoCo point families (state = qpos, qvel);
- `straight_line_controller`: a = clip(3 (g − s), −1, 1), for the analytic point robots
  (state = position): unclipped, it moves straight at the goal, and the distance shrinks by
  0.7 every step (s' = s + 0.1 a), so its values have a closed form.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Controller = Callable[[np.ndarray, np.ndarray, int], np.ndarray]

_LOG_2PI = math.log(2.0 * math.pi)


def zero_policy(goals: np.ndarray, state: np.ndarray, action_dim: int) -> np.ndarray:
    """Standing still: all-zero actions."""
    return np.zeros((len(state), action_dim))


def p_controller(goals: np.ndarray, state: np.ndarray, action_dim: int) -> np.ndarray:
    """a = clip(3 (g − xy) − v, −1, 1) on a state [x, y, z, vx, vy, vz] (MuJoCo point mass)."""
    del action_dim
    return np.clip(3.0 * (goals - state[:, :2]) - state[:, 3:5], -1.0, 1.0)


def straight_line_controller(goals: np.ndarray, state: np.ndarray, action_dim: int) -> np.ndarray:
    """a = clip(3 (g − s), −1, 1) on a state [x, y] (the analytic point robots)."""
    del action_dim
    return np.clip(3.0 * (goals - state[:, :2]), -1.0, 1.0)


# the reference controller of each family drat ships (`drat estimate` refuses the others)
REFERENCE_CONTROLLERS: dict[str, tuple[str, Controller]] = {
    "point-robot": (
        "straight-line controller a = clip(3 (g - s), -1, 1)",
        straight_line_controller,
    ),
    "sparse-point-robot": (
        "straight-line controller a = clip(3 (g - s), -1, 1)",
        straight_line_controller,
    ),
    "point-robot-params": ("P-controller a = clip(3 (g - xy) - v, -1, 1)", p_controller),
    "point-robot-goal-params-sparse": (
        "P-controller a = clip(3 (g - xy) - v, -1, 1)",
        p_controller,
    ),
    "hopper-params": ("standing still (a = 0)", zero_policy),
    "walker-params": ("standing still (a = 0)", zero_policy),
}


@dataclass(frozen=True)
class GaussianPolicy:
    """a ~ N(controller(g_task, s), std² I), unclipped (the family clips to [−1, 1] when it
    scales actions to its actuators); std 0 is the deterministic controller itself."""

    controller: Controller
    goals: np.ndarray  # [n_tasks, G] every task's goal (G = 0 where tasks have none)
    action_dim: int
    std: float

    uses_obs = False  # reads the family state (the checkpoint's policy reads observations)

    @property
    def deterministic(self) -> bool:
        return self.std == 0.0

    def draw(
        self, task_ids: np.ndarray, state: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(action, pre-squash action, log-probability): the action itself twice here."""
        a = self.sample(task_ids, state, rng)
        return a, a, self.log_prob(task_ids, state, a)

    def mean(self, task_ids: np.ndarray, state: np.ndarray) -> np.ndarray:
        return self.controller(self.goals[task_ids], state, self.action_dim)

    def sample(
        self, task_ids: np.ndarray, state: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        m = self.mean(task_ids, state)
        if self.std == 0.0:
            return m
        return m + self.std * rng.standard_normal(m.shape)

    def log_prob(self, task_ids: np.ndarray, state: np.ndarray, action: np.ndarray) -> np.ndarray:
        """log density of `action[n]` under task `task_ids[n]` (−inf off the mean at std 0)."""
        m = self.mean(task_ids, state)
        if self.std == 0.0:
            same = np.all(np.asarray(action) == m, axis=-1)
            return np.where(same, 0.0, -np.inf)
        z = (np.asarray(action) - m) / self.std
        return -0.5 * np.sum(z * z, axis=-1) - self.action_dim * (
            math.log(self.std) + 0.5 * _LOG_2PI
        )
