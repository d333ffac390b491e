"""Gymnasium v5 locomotion models with rand-param dynamics: hopper, walker, ant, humanoid.

The MJCF files are read at run time from the installed Gymnasium package (never copied),
with Gymnasium's timestep and frame_skip: hopper and walker 0.002 s × 4 = 0.008 s per step
(the legacy rand_param_envs XMLs used 0.004 s × 4 = 0.016 s), ant 0.01 s × 5, humanoid
0.003 s × 5. Resets, observations, healthy rules and reward terms follow Gymnasium v5 (the
healthy bonus is paid only while healthy); rewards and terminations read the state
`[qpos, qvel]` before and after the step, so they can be recomputed for any task.
Control costs are on the actuator controls, i.e. the normalised action scaled to the
control range, as Gymnasium's (equal to the action for hopper, walker and ant).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import MujocoFamily
from drat_cli.envs.common import XYGoalRewards
from drat_cli.envs.mujoco_family import (
    MujocoFamilyConfig,
    MujocoTaskFamily,
    broadcast_reward,
    gymnasium_asset,
    half_circle_goals,
    sparse_goal_reward,
)

LEGACY_NOTE = "the legacy rand_param_envs XMLs used timestep 0.004 s x 4 = 0.016 s"


@dataclass
class HopperParamsConfig(MujocoFamilyConfig):
    name: str = "hopper-params"
    n_train_tasks: int = 40
    n_test_tasks: int = 10


@dataclass
class WalkerParamsConfig(MujocoFamilyConfig):
    name: str = "walker-params"
    n_train_tasks: int = 40
    n_test_tasks: int = 10


@dataclass
class AntGoalParamsSparseConfig(MujocoFamilyConfig):
    name: str = "ant-goal-params-sparse"
    n_train_tasks: int = 100
    n_test_tasks: int = 30
    goal_distance: float = 2.0  # radius of the half circle the goals lie on
    goal_radius: float = 0.8  # sparse reward radius

    RANGES: ClassVar[dict[str, str]] = {"goal_distance": "> 0", "goal_radius": "> 0"}


@dataclass
class HumanoidGoalParamsSparseConfig(MujocoFamilyConfig):
    name: str = "humanoid-goal-params-sparse"
    n_train_tasks: int = 100
    n_test_tasks: int = 30
    goal_distance: float = 2.0
    goal_radius: float = 0.8

    RANGES: ClassVar[dict[str, str]] = {"goal_distance": "> 0", "goal_radius": "> 0"}


class _ForwardParams(MujocoTaskFamily):
    """Planar runners (hopper, walker): r = Δx/dt + healthy − 1e-3·||a||², shared by tasks."""

    sparse = False
    shared_reward = True
    max_path_length = 200
    frame_skip = 4
    reset_noise_scale = 5e-3
    asset: ClassVar[str] = ""
    healthy_z: ClassVar[tuple[float, float]] = (-np.inf, np.inf)
    healthy_angle: ClassVar[tuple[float, float]] = (-np.inf, np.inf)
    healthy_state: ClassVar[tuple[float, float]] = (-np.inf, np.inf)
    healthy_reward: ClassVar[float] = 1.0
    ctrl_cost_weight: ClassVar[float] = 1e-3

    def model_xml(self) -> str:
        return gymnasium_asset(self.asset)

    def observe(self, state: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """Gymnasium v5: qpos without x, and qvel clipped to ±10."""
        return np.concatenate(
            # np.minimum(np.maximum(·)) is np.clip, without its cost on small arrays
            [self.qpos(state)[..., 1:], np.minimum(np.maximum(self.qvel(state), -10.0), 10.0)],
            axis=-1,
        )

    def healthy(self, state: np.ndarray) -> np.ndarray:
        """lo < z < hi, lo < angle < hi and, where bounded, lo < s < hi on Gymnasium's
        state_vector()[2:]: one comparison per column of state[1:k] with the column's
        tightest bounds (x > a and x > b is x > max(a, b), NaN and ±inf included)."""
        stop, lo, hi = self._healthy_bounds
        picked = state[..., 1:stop]
        return np.asarray(((lo < picked) & (picked < hi)).all(axis=-1))

    @functools.cached_property
    def _healthy_bounds(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(k, lower, upper bounds) of `healthy`'s columns 1..k-1 of the state."""
        bounds = [self.healthy_z, self.healthy_angle]  # columns 1 (z) and 2 (angle)
        lo, hi = self.healthy_state
        if np.isfinite(lo) or np.isfinite(hi):  # Gymnasium's state_vector()[2:]
            angle_lo, angle_hi = self.healthy_angle
            bounds[1] = (max(angle_lo, lo), min(angle_hi, hi))
            bounds += [(lo, hi)] * (self.state_dim - 3)
        low, high = (np.array([b[k] for b in bounds], dtype=np.float64) for k in (0, 1))
        return 1 + len(bounds), low, high

    def terminated(self, next_state: np.ndarray) -> np.ndarray:
        return ~self.healthy(next_state)

    def reward(
        self,
        task_ids: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        forward = (next_state[..., 0] - state[..., 0]) / self.dt
        alive = self.healthy_reward * self.healthy(next_state)
        r = forward + alive - self.control_cost(action, self.ctrl_cost_weight)
        return broadcast_reward(r, task_ids, state)

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        info.update(
            {
                "obs": "qpos[1:], clip(qvel, ±10) (Gymnasium v5)",
                "reward": "(x' - x)/dt + 1·healthy(s') - 1e-3·||a||^2 (same for every task)",
                "termination": self.termination_note,
                "timestep": f"{info['timestep']} ({LEGACY_NOTE})",
            }
        )
        return info

    termination_note: ClassVar[str] = ""


class HopperParams(_ForwardParams):
    """Gymnasium v5 hopper with random mass, inertia, damping and friction (PEARL's task)."""

    Config = HopperParamsConfig
    name = "hopper-params"
    obs_dim, state_dim, action_dim = 11, 12, 3
    asset = "hopper.xml"
    healthy_z = (0.7, np.inf)
    healthy_angle = (-0.2, 0.2)
    healthy_state = (-100.0, 100.0)
    model_note = "Gymnasium v5 hopper.xml"
    termination_note = "unhealthy: not (z > 0.7, |angle| < 0.2, |qpos[2:], qvel| < 100)"


class WalkerParams(_ForwardParams):
    """Gymnasium v5 walker2d with random mass, inertia, damping and friction."""

    Config = WalkerParamsConfig
    name = "walker-params"
    obs_dim, state_dim, action_dim = 17, 18, 6
    asset = "walker2d_v5.xml"
    healthy_z = (0.8, 2.0)
    healthy_angle = (-1.0, 1.0)
    model_note = "Gymnasium v5 walker2d_v5.xml (both feet friction 1.9)"
    termination_note = "unhealthy: not (0.8 < z < 2, -1 < angle < 1)"


class _GoalParams(XYGoalRewards, MujocoTaskFamily):
    """Goal reaching with a sparse goal term on the body's xy = qpos[0:2] after the step."""

    sparse = True
    shared_reward = False
    max_path_length = 200
    frame_skip = 5

    def sample_goals(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return half_circle_goals(n, float(self.cfg.goal_distance), rng)

    def goal_terms(self, goals: np.ndarray, next_state: np.ndarray, dense: bool) -> np.ndarray:
        diff = next_state[..., :2] - goals
        d = np.sqrt(np.sum(diff * diff, axis=-1))
        if dense:
            return self.dense_goal_term(diff, d)
        return sparse_goal_reward(d, self.goal_radius)

    def dense_goal_term(self, diff: np.ndarray, distance: np.ndarray) -> np.ndarray:
        return -distance


class AntGoalParamsSparse(_GoalParams):
    """Gymnasium v5 ant reaching goals on a half circle of radius 2 (HFR's sparse ant-goal).

    r = [1 - d/0.8 if d <= 0.8 else 0] + 0.05 - 0.005·||a||²; dense: -||xy - g||₁ instead of
    the sparse term. The ant never terminates (docs/envs.md), and sees its own xy.
    """

    Config = AntGoalParamsSparseConfig
    name = "ant-goal-params-sparse"
    obs_dim = state_dim = 29
    action_dim = 8
    reset_noise_scale = 0.1
    survive_reward: ClassVar[float] = 0.05
    ctrl_cost_weight: ClassVar[float] = 0.005
    model_note = "Gymnasium v5 ant.xml"

    def model_xml(self) -> str:
        return gymnasium_asset("ant.xml")

    def initial_qpos_qvel(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Gymnasium v5 ant: U(±0.1) on qpos, N(0, 0.1²) on qvel."""
        s = self.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(-s, s, size=(n, self.nq))
        qvel = self.init_qvel + s * rng.standard_normal(size=(n, self.nv))
        return qpos, qvel

    def dense_goal_term(self, diff: np.ndarray, distance: np.ndarray) -> np.ndarray:
        return -np.sum(np.abs(diff), axis=-1)

    def reward_for_goals(
        self,
        goals: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        shared = self.survive_reward - self.control_cost(action, self.ctrl_cost_weight)
        return self.goal_terms(goals, next_state, dense) + shared

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        r, g = self.cfg.goal_radius, self.cfg.goal_distance
        info.update(
            {
                "obs": "xy, qpos[2:], qvel (= qpos, qvel)",
                "goals": f"on the upper half circle of radius {g:g} (evenly spaced, shuffled)",
                "reward": f"(1 - d/{r:g} if d <= {r:g} else 0) + 0.05 - 0.005·||a||^2, "
                "d = ||xy' - g||_2; dense: -||xy' - g||_1 + 0.05 - 0.005·||a||^2",
                "termination": "never",
            }
        )
        return info


class HumanoidGoalParamsSparse(_GoalParams):
    """Gymnasium v5 humanoid reaching goals on a half circle of radius 2 with its torso.

    r = [1 - d/0.8 if d <= 0.8 else 0] + 5·healthy(s') - 0.1·||ctrl||², d = ||torso xy - g||;
    dense: -d instead of the sparse term (our choice: the paper names no dense goal term).
    Observation: torso xy, then Gymnasium v5's 348 numbers (qpos[2:], qvel, cinert[1:],
    cvel[1:], qfrc_actuator[6:], cfrc_ext[1:]), computed after `mj_forward` and
    `mj_rnePostConstraint` at the new state.
    """

    Config = HumanoidGoalParamsSparseConfig
    name = "humanoid-goal-params-sparse"
    obs_dim, state_dim, action_dim = 350, 47, 17
    # not mjx: MJX implements no PGS solver (humanoid.xml's), nor the observation extras
    backends: tuple[str, ...] = ("mujoco", "dm-control")
    reset_noise_scale = 1e-2
    n_obs_extra = 303
    healthy_z: ClassVar[tuple[float, float]] = (1.0, 2.0)
    healthy_reward: ClassVar[float] = 5.0
    ctrl_cost_weight: ClassVar[float] = 0.1
    model_note = "Gymnasium v5 humanoid.xml"

    def model_xml(self) -> str:
        return gymnasium_asset("humanoid.xml")

    def observe(self, state: np.ndarray, extra: np.ndarray) -> np.ndarray:
        return np.concatenate([state, extra], axis=-1)

    def obs_extra(self, model: Any, data: Any, out: np.ndarray) -> None:
        import mujoco

        mujoco.mj_forward(model, data)
        mujoco.mj_rnePostConstraint(model, data)
        parts = (data.cinert[1:], data.cvel[1:], data.qfrc_actuator[6:], data.cfrc_ext[1:])
        i = 0
        for part in parts:
            flat = part.reshape(-1)
            out[i : i + flat.size] = flat
            i += flat.size

    def healthy(self, state: np.ndarray) -> np.ndarray:
        z = state[..., 2]
        return (self.healthy_z[0] < z) & (z < self.healthy_z[1])

    def terminated(self, next_state: np.ndarray) -> np.ndarray:
        return ~self.healthy(next_state)

    def reward_for_goals(
        self,
        goals: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        alive = self.healthy_reward * self.healthy(next_state)
        shared = alive - self.control_cost(action, self.ctrl_cost_weight)
        return self.goal_terms(goals, next_state, dense) + shared

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        r, g = self.cfg.goal_radius, self.cfg.goal_distance
        info.update(
            {
                "obs": "torso xy (2), then Gymnasium v5 humanoid obs (348)",
                "goals": f"on the upper half circle of radius {g:g} (evenly spaced, shuffled)",
                "reward": f"(1 - d/{r:g} if d <= {r:g} else 0) + 5·healthy(s') - 0.1·||ctrl||^2, "
                "d = ||torso xy' - g||_2; dense: -d + the same terms",
                "termination": "unhealthy: torso z outside (1, 2)",
            }
        )
        return info


# mypy checks these built-ins against the protocol in drat_cli.api (`make lint` fails on a drift)
_: tuple[type[MujocoFamily], ...] = (
    HopperParams,
    WalkerParams,
    AntGoalParamsSparse,
    HumanoidGoalParamsSparse,
)
