"""dm_control suite domains with rand-param dynamics: walker-walk and cheetah-run.

The suite's own physics (its MJCF and `Physics` subclass), initial-state randomisation
and observations come from the suite task objects; the same rand_param_envs multipliers
apply to the suite model. The reward is the suite task's `get_reward`, rewritten as a
vectorised function of the state so relabelers can call it; the state therefore carries,
after qpos and qvel, the physics quantities that reward reads (a test checks it equals
the suite task's reward). Tasks differ only in dynamics. Runs on the `dm-control` backend
only, which builds the physics through `make_physics()` and resets through the suite
task (`make_suite_task`); dm_control is imported only when such a family is built.

Control: walker at the suite's control timestep (0.025 s = 10 physics steps); cheetah with
an action repeat of 4 (0.04 s, as PlaNet/Dreamer use for DMC) since its suite control
step equals the physics step; 200 control steps per episode (5 s and 8 s).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from types import ModuleType
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import MujocoFamily
from drat_cli.envs.mujoco_family import MujocoFamilyConfig, MujocoTaskFamily, broadcast_reward


def import_suite_domain(domain: str) -> ModuleType:
    """Import `dm_control.suite.<domain>` without GLFW's no-display warning (we never render)."""
    import importlib

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", module="glfw")
        return importlib.import_module(f"dm_control.suite.{domain}")


@dataclass
class DmcWalkerWalkParamsConfig(MujocoFamilyConfig):
    name: str = "dmc-walker-walk-params"
    n_train_tasks: int = 40
    n_test_tasks: int = 10


@dataclass
class DmcCheetahRunParamsConfig(MujocoFamilyConfig):
    name: str = "dmc-cheetah-run-params"
    n_train_tasks: int = 40
    n_test_tasks: int = 10


class DmcSuiteFamily(MujocoTaskFamily):
    """A suite domain and task; state = [qpos, qvel, reward features]."""

    backends: tuple[str, ...] = ("dm-control",)
    sparse = False
    shared_reward = True
    max_path_length = 200
    domain: ClassVar[str] = ""
    n_features: ClassVar[int] = 0

    @property
    def _suite(self) -> ModuleType:
        # looked up on use (imports are cached) so the family stays picklable
        return import_suite_domain(self.domain)

    def _state_size(self) -> int:
        return self.nq + self.nv + self.n_features

    def model_xml(self) -> str:
        xml, _ = self._suite.get_model_and_assets()
        return xml.decode() if isinstance(xml, bytes) else xml

    def model_assets(self) -> dict[str, bytes]:
        return dict(self._suite.get_model_and_assets()[1])

    def make_physics(self) -> Any:
        """A fresh suite `Physics` (the domain's subclass) on the nominal model."""
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore")
            return self._suite.Physics.from_xml_string(self.model_xml(), self.model_assets())

    def make_suite_task(self, random: np.random.RandomState) -> Any:
        raise NotImplementedError

    def features(self, physics: Any) -> list[float]:
        """The physics quantities the suite reward reads, through the suite's accessors."""
        raise NotImplementedError

    def read_state(self, physics: Any, out: np.ndarray) -> None:
        nq, nv = self.nq, self.nv
        out[:nq] = physics.data.qpos
        out[nq : nq + nv] = physics.data.qvel
        out[nq + nv :] = self.features(physics)

    def read_observation(self, task: Any, physics: Any, out: np.ndarray) -> None:
        """The suite task's observation dict, flattened in its key order."""
        obs = task.get_observation(physics)
        out[:] = np.concatenate([np.ravel(v) for v in obs.values()])

    def observe(self, state: np.ndarray, extra: np.ndarray) -> np.ndarray:
        return np.array(extra, dtype=np.float64)

    def initial_qpos_qvel(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError(
            f"env {self.name}: episodes start through the suite task's initialize_episode."
        )

    def feature(self, state: np.ndarray, k: int) -> np.ndarray:
        return state[..., self.nq + self.nv + k]

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        info.update(
            {
                "state": f"qpos ({self.nq}), qvel ({self.nv}), then {self.feature_note}",
                "termination": "never (time limit only)",
                "model": f"dm_control suite {self.domain}.xml",
            }
        )
        return info

    feature_note: ClassVar[str] = ""


class DmcWalkerWalkParams(DmcSuiteFamily):
    """dm_control walker-walk (move speed 1 m/s) with rand-param dynamics."""

    Config = DmcWalkerWalkParamsConfig
    name = "dmc-walker-walk-params"
    obs_dim, state_dim, action_dim = 24, 21, 6
    n_obs_extra = 24  # the observation is the suite's, read per slot
    domain = "walker"
    frame_skip = 10
    n_features = 3
    move_speed: ClassVar[float] = 1.0  # dm_control.suite.walker._WALK_SPEED
    stand_height: ClassVar[float] = 1.2  # dm_control.suite.walker._STAND_HEIGHT
    feature_note = "torso height, torso upright (xmat zz), torso subtree x velocity"

    def make_suite_task(self, random: np.random.RandomState) -> Any:
        return self._suite.PlanarWalker(move_speed=self.move_speed, random=random)

    def features(self, physics: Any) -> list[float]:
        return [physics.torso_height(), physics.torso_upright(), physics.horizontal_velocity()]

    def reward(
        self,
        task_ids: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        """`PlanarWalker.get_reward` on the features of `next_state`."""
        from dm_control.utils import rewards

        h, upright, v = (self.feature(next_state, k) for k in range(3))
        standing = rewards.tolerance(
            h, bounds=(self.stand_height, float("inf")), margin=self.stand_height / 2
        )
        stand_reward = (3 * standing + (1 + upright) / 2) / 4
        move_reward = rewards.tolerance(
            v,
            bounds=(self.move_speed, float("inf")),
            margin=self.move_speed / 2,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return broadcast_reward(stand_reward * (5 * move_reward + 1) / 6, task_ids, state)

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        info.update(
            {
                "obs": "suite walker: orientations (14), height (1), velocity (9)",
                "reward": "suite walker-walk: stand (height >= 1.2, upright) x move "
                "(subtree x velocity >= 1 m/s), in [0, 1]",
            }
        )
        return info


class DmcCheetahRunParams(DmcSuiteFamily):
    """dm_control cheetah-run (target speed 10 m/s) with rand-param dynamics."""

    Config = DmcCheetahRunParamsConfig
    name = "dmc-cheetah-run-params"
    obs_dim, state_dim, action_dim = 17, 19, 6
    n_obs_extra = 17
    domain = "cheetah"
    frame_skip = 4
    n_features = 1
    run_speed: ClassVar[float] = 10.0  # dm_control.suite.cheetah._RUN_SPEED
    feature_note = "torso subtree x velocity"

    def make_suite_task(self, random: np.random.RandomState) -> Any:
        return self._suite.Cheetah(random=random)

    def features(self, physics: Any) -> list[float]:
        return [physics.speed()]

    def reward(
        self,
        task_ids: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        """`Cheetah.get_reward` on the speed in `next_state`."""
        from dm_control.utils import rewards

        r = rewards.tolerance(
            self.feature(next_state, 0),
            bounds=(self.run_speed, float("inf")),
            margin=self.run_speed,
            value_at_margin=0,
            sigmoid="linear",
        )
        return broadcast_reward(r, task_ids, state)

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        info.update(
            {
                "obs": "suite cheetah: position qpos[1:] (8), velocity (9)",
                "reward": "suite cheetah-run: linear in the subtree x velocity up to 10 m/s, "
                "in [0, 1]",
            }
        )
        return info


# mypy checks these built-ins against the protocol in drat_cli.api (`make lint` fails on a drift)
_: tuple[type[MujocoFamily], ...] = (DmcWalkerWalkParams, DmcCheetahRunParams)
