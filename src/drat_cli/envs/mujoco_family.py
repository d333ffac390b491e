"""What every MuJoCo-simulated family shares, and the hooks the simulator backends call.

A `MujocoTaskFamily` stays backend-free: it owns the nominal MJCF, the task arrays
(rand-param multipliers, goals) and the vectorised rewards; the `mujoco` and `dm-control`
backends own the simulators. What a backend reads from the family:

- `model_xml()` / `model_assets()`: the nominal MJCF string and the files it includes;
- `nominal`: copies of the nominal randomised fields (`rand_params.nominal_params`), and
  `task_params(task_id)`: that task's multipliers, to pass to `rand_params.apply_params`;
- `frame_skip`: physics steps per environment step (`mj_step(..., nstep=frame_skip)`);
- `action_to_ctrl(actions)`: normalised [-1, 1] actions to actuator controls;
- `initial_qpos_qvel(rng, n)`: Gymnasium-v5-style start states for `n` resets;
- the state layout: `state = [qpos, qvel]` (`nq + nv` numbers), read after every step;
- `observe(state, extra)`: observations from states, vectorised over slots, where `extra`
  is `[n, n_obs_extra]` written per slot by `obs_extra(model, data, out)` for families
  whose observation needs more than qpos and qvel (humanoid's com inertia and forces).

Rewards and terminations are functions of `(task, state, action, next_state)` only, so
relabelers can recompute them for any task, and the backends compute the stepping reward
with the very same function.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import TaskSet
from drat_cli.envs.common import FamilyConfig, TaskFamilyBase
from drat_cli.envs.rand_params import (
    describe_params,
    multiplier_ranges,
    nominal_params,
    sample_multipliers,
)


@dataclass
class MujocoFamilyConfig(FamilyConfig):
    """Keys shared by the rand-param families."""

    log_scale_limit: float = 3.0

    RANGES: ClassVar[dict[str, str]] = {"log_scale_limit": ">= 0"}


def gymnasium_asset(filename: str) -> str:
    """MJCF text of a model shipped with the installed Gymnasium (read, never copied here).

    Located through the import system without importing Gymnasium, which is slow to import.
    """
    spec = importlib.util.find_spec("gymnasium")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError(
            f"the MuJoCo model {filename!r} is read from the installed Gymnasium package, "
            "which is missing; install it with `pip install 'gymnasium>=1.0'`."
        )
    path = Path(spec.origin).parent / "envs" / "mujoco" / "assets" / filename
    return path.read_text()


def half_circle_goals(n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """`n` goals evenly spaced on the upper half circle, shuffled (oyster's sparse rule)."""
    angles = np.linspace(0.0, np.pi, n)
    rng.shuffle(angles)
    return radius * np.stack([np.cos(angles), np.sin(angles)], axis=-1)


def sparse_goal_reward(distance: np.ndarray, radius: float) -> np.ndarray:
    """1 - d / radius inside the radius, 0 outside: reaches 1 at the goal."""
    return np.where(distance <= radius, 1.0 - distance / radius, 0.0)


def broadcast_reward(reward: np.ndarray, task_ids: Any, state: np.ndarray) -> np.ndarray:
    """A task-independent reward expanded to `broadcast(task_ids.shape, state.shape[:-1])`."""
    ids_shape, batch_shape = np.shape(task_ids), np.shape(state)[:-1]
    if ids_shape == batch_shape == np.shape(reward):  # the stepping case: nothing to expand
        return np.asarray(reward, dtype=np.float64)
    shape = np.broadcast_shapes(ids_shape, batch_shape)
    return np.array(np.broadcast_to(reward, shape), dtype=np.float64)


class MujocoTaskFamily(TaskFamilyBase):
    """Base for families simulated by MuJoCo with rand_param_envs dynamics randomisation.

    Subclasses set the class facts (`name`, sizes, `max_path_length`, `frame_skip`,
    `reset_noise_scale`), `model_xml()`, `reward()`, and `sample_goals()` where tasks have
    goals. Sizes are class attributes so tools can list them without compiling a model;
    `__init__` checks them against the compiled model.
    """

    Config: ClassVar[type] = MujocoFamilyConfig
    backends: tuple[str, ...] = ("mujoco", "dm-control", "mjx")
    frame_skip: int = 1
    reset_noise_scale: ClassVar[float] = 0.0
    n_obs_extra: int = 0
    model_note: ClassVar[str] = ""

    def __init__(self, cfg: Any = None) -> None:
        import mujoco

        self.nominal_model = mujoco.MjModel.from_xml_string(self.model_xml(), self.model_assets())
        m = self.nominal_model
        self.nominal = nominal_params(m)
        self.nq, self.nv, self.nu = int(m.nq), int(m.nv), int(m.nu)
        self.timestep = float(m.opt.timestep)
        self.dt = self.timestep * self.frame_skip
        self.init_qpos = np.array(m.qpos0, dtype=np.float64)
        self.init_qvel = np.zeros(self.nv)
        lo, hi = np.array(m.actuator_ctrlrange, dtype=np.float64).T
        self.ctrl_center = (hi + lo) / 2.0
        self.ctrl_half_range = (hi - lo) / 2.0
        super().__init__(cfg)
        self._check_sizes()

    def _check_sizes(self) -> None:
        found = {"action_dim": self.nu, "state_dim": self._state_size()}
        for key, value in found.items():
            if getattr(self, key) != value:
                raise RuntimeError(
                    f"env {self.name}: class attribute {key}={getattr(self, key)} but the "
                    f"compiled model gives {value}; the installed model file changed."
                )

    def _state_size(self) -> int:
        return self.nq + self.nv

    # -- model ------------------------------------------------------------------------
    def model_xml(self) -> str:
        """The nominal MJCF string the backends compile (one model per slot)."""
        raise NotImplementedError

    def model_assets(self) -> dict[str, bytes]:
        """Files the MJCF includes, by name (none for the self-contained models)."""
        return {}

    # -- tasks ------------------------------------------------------------------------
    def sample_goals(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.zeros((n, 0))

    def sample_task_set(self, n: int, rng: np.random.Generator) -> TaskSet:
        params = sample_multipliers(self.nominal, n, rng, float(self.cfg.log_scale_limit))
        return TaskSet(goals=self.sample_goals(n, rng), params=params)

    def task_params(self, task_id: int) -> dict[str, np.ndarray]:
        """One task's multiplier arrays, shaped like the model fields."""
        return {name: values[int(task_id)] for name, values in self.tasks.params.items()}

    # -- simulation hooks -------------------------------------------------------------
    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        """Normalised actions (any leading shape) to controls inside the actuator ranges."""
        clipped = np.minimum(np.maximum(action, -1.0), 1.0)  # np.clip is slow on small arrays
        return self.ctrl_center + self.ctrl_half_range * clipped

    def initial_qpos_qvel(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Gymnasium v5's reset: nominal qpos0 and zero velocity plus U(±scale) noise."""
        s = self.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(-s, s, size=(n, self.nq))
        qvel = self.init_qvel + rng.uniform(-s, s, size=(n, self.nv))
        return qpos, qvel

    def qpos(self, state: np.ndarray) -> np.ndarray:
        return state[..., : self.nq]

    def qvel(self, state: np.ndarray) -> np.ndarray:
        return state[..., self.nq : self.nq + self.nv]

    def observe(self, state: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """Observations for `state[n, state_dim]`; default: the state itself."""
        return np.array(state, dtype=np.float64)

    def obs_extra(self, model: Any, data: Any, out: np.ndarray) -> None:
        """Write the observation entries not derived from the state into `out` (one slot)."""

    def control_cost(self, action: np.ndarray, weight: float) -> np.ndarray:
        """weight · ||ctrl||² on the actuator controls, as Gymnasium's `data.ctrl` cost."""
        ctrl = self.action_to_ctrl(action)
        return weight * np.einsum("...i,...i->...", ctrl, ctrl)

    # -- docs -------------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        info = super().describe()
        info.update(
            {
                "state_dim": self.state_dim,
                "state": f"qpos ({self.nq}), qvel ({self.nv})",
                "timestep": f"{self.timestep:g} s x frame_skip {self.frame_skip} "
                f"= {self.dt:g} s per step",
                "varying parameters": describe_params(float(self.cfg.log_scale_limit)),
            }
        )
        if self.model_note:
            info["model"] = self.model_note
        return info

    def multiplier_ranges(self) -> dict[str, tuple[float, float]]:
        return multiplier_ranges(float(self.cfg.log_scale_limit))
