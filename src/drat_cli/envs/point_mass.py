"""Point robots with MuJoCo dynamics: a sphere sliding on a floor, with rand-param physics.

The sphere has actuated x and y slide joints and an unactuated z slide joint, so gravity
presses it on the floor and contact friction (`geom_friction`, mass-dependent normal
force) resists sliding; joint damping (`dof_damping`) and `body_mass` / `body_inertia`
set how it accelerates. It cannot roll (no hinge joints), so it slides like a puck.

Tuning (checked by a test): timestep 0.01 s (Euler, implicit damping) × frame_skip 5 =
0.05 s per step, gear 10 N, nominal mass 1 kg, friction 0.1, damping 1 N·s/m. Under
nominal physics a P-controller gets within 0.1 of a goal at distance 1 in 18 of the 50 steps
(the requirement is 60 %, 30 steps); extreme tasks (heavy and high friction) are slow.

Observation = state = [qpos (x, y, z), qvel (x, y, z)]; the reward reads (x, y) after the
step, as oyster's point robot does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import MujocoFamily
from drat_cli.envs.common import XYGoalRewards
from drat_cli.envs.mujoco_family import (
    MujocoFamilyConfig,
    MujocoTaskFamily,
    half_circle_goals,
    sparse_goal_reward,
)

POINT_MASS_XML = """\
<mujoco model="point_mass_params">
  <option timestep="0.01" integrator="Euler"/>
  <default>
    <joint type="slide" damping="1" limited="false"/>
    <geom condim="3" friction="0.1 0.005 0.0001"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="10"/>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="4 4 0.1" rgba="0.8 0.9 0.8 1"/>
    <body name="pointmass" pos="0 0 0.05">
      <joint name="slide_x" axis="1 0 0"/>
      <joint name="slide_y" axis="0 1 0"/>
      <joint name="slide_z" axis="0 0 1" damping="0"/>
      <geom name="pointmass" type="sphere" size="0.05" mass="1" rgba="0.8 0.3 0.3 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="force_x" joint="slide_x"/>
    <motor name="force_y" joint="slide_y"/>
  </actuator>
</mujoco>
"""


@dataclass
class PointRobotParamsConfig(MujocoFamilyConfig):
    name: str = "point-robot-params"


@dataclass
class PointRobotGoalParamsSparseConfig(MujocoFamilyConfig):
    name: str = "point-robot-goal-params-sparse"
    goal_radius: float = 0.2

    RANGES: ClassVar[dict[str, str]] = {"goal_radius": "> 0"}


def _xy_distance(goals: np.ndarray, next_state: np.ndarray) -> np.ndarray:
    diff = next_state[..., :2] - goals
    return np.sqrt(np.sum(diff * diff, axis=-1))


class PointRobotParams(XYGoalRewards, MujocoTaskFamily):
    """Dense point mass: goals uniform in [-1, 1]^2, start near the origin, horizon 50."""

    Config: ClassVar[type] = PointRobotParamsConfig
    name = "point-robot-params"
    sparse = False
    shared_reward = False
    obs_dim = state_dim = 6
    action_dim = 2
    max_path_length = 50
    frame_skip = 5
    reset_noise_scale = 0.01
    model_note = "planar point mass (drat's MJCF), sliding on a floor"

    def model_xml(self) -> str:
        return POINT_MASS_XML

    def sample_goals(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(n, 2))

    def initial_qpos_qvel(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Origin plus U(±0.01) on x and y position and velocity; z starts at rest."""
        s = self.reset_noise_scale
        qpos = np.tile(self.init_qpos, (n, 1))
        qvel = np.zeros((n, self.nv))
        qpos[:, :2] += rng.uniform(-s, s, size=(n, 2))
        qvel[:, :2] += rng.uniform(-s, s, size=(n, 2))
        return qpos, qvel

    def reward_for_goals(
        self,
        goals: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        return -_xy_distance(goals, next_state)

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        info.update(
            {
                "obs": "qpos (x, y, z), qvel (x, y, z)",
                "goals": "uniform in [-1, 1]^2; start at the origin + U(±0.01) noise",
                "reward": "-||xy' - g||",
                "termination": "never",
            }
        )
        return info


class PointRobotGoalParamsSparse(PointRobotParams):
    """Sparse point mass: goals on the unit half circle, reward 1 - d/0.2 within 0.2."""

    Config = PointRobotGoalParamsSparseConfig
    name = "point-robot-goal-params-sparse"
    sparse = True

    def sample_goals(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return half_circle_goals(n, 1.0, rng)

    def reward_for_goals(
        self,
        goals: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        d = _xy_distance(goals, next_state)
        if dense:
            return -d
        return sparse_goal_reward(d, self.goal_radius)

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        r = self.cfg.goal_radius
        info.update(
            {
                "goals": "on the unit half circle (angles evenly spaced in [0, pi], shuffled); "
                "start at the origin + U(±0.01) noise",
                "reward": f"1 - d/{r:g} if d <= {r:g} else 0 (d = ||xy' - g||); dense: -d",
            }
        )
        return info


# mypy checks these built-ins against the protocol in drat_cli.api (`make lint` fails on a drift)
_: tuple[type[MujocoFamily], ...] = (PointRobotParams, PointRobotGoalParamsSparse)
