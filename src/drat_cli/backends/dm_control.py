"""The `dm-control` backend: `dm_control.mujoco.Physics`, one per slot.

Runs every MuJoCo family from the same MJCF and the same parameter rule as the `mujoco`
backend (`Physics.from_xml_string`, multipliers on `physics.model`, `mj_setConst`), so
the two produce the same trajectories; and it runs the dm_control suite families
(`dmc-*`) through their suite `Physics` subclass and suite task (episode initialisation,
observation). Physics warnings (divergence) are logged rather than raised, matching
MuJoCo's own behaviour under the `mujoco` backend. dm_control is imported only here,
when an environment is built.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import Backend, MujocoFamily
from drat_cli.backends.slots import SlotVecEnv, check_pairing
from drat_cli.envs.rand_params import apply_params


@dataclass
class DmControlConfig:
    pass


def _physics_class() -> Any:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", module="glfw")
        from dm_control.mujoco import Physics
    return Physics


class DmControlVecEnv(SlotVecEnv):
    """Slots backed by `dm_control.mujoco.Physics` built from the family's MJCF."""

    def _build(self) -> None:
        physics_cls = _physics_class()
        xml, assets = self.family.model_xml(), self.family.model_assets()
        self.physics = [physics_cls.from_xml_string(xml, assets or None) for _ in range(self.n)]
        self._nq = int(self.family.nq)
        self._nqv = int(self.family.nq + self.family.nv)

    def _apply_task(self, slot: int, task_id: int) -> None:
        p = self.physics[slot]
        apply_params(p.model.ptr, p.data.ptr, self.family.nominal, self.family.task_params(task_id))

    def _set_state(self, slot: int, qpos: np.ndarray, qvel: np.ndarray) -> None:
        p = self.physics[slot]
        with p.reset_context():
            p.data.qpos[:] = qpos
            p.data.qvel[:] = qvel
        self._read(slot)

    def _read(self, slot: int) -> None:
        p = self.physics[slot]
        self.state[slot, : self._nq] = p.data.qpos
        self.state[slot, self._nq : self._nqv] = p.data.qvel
        if self.family.n_obs_extra:
            self.family.obs_extra(p.model.ptr, p.data.ptr, self.extra[slot])

    def _advance(self, ctrl: np.ndarray, slots: np.ndarray) -> None:
        nstep = int(self.family.frame_skip)
        for i in slots.tolist():
            p = self.physics[i]
            p.set_control(ctrl[i])
            with p.suppress_physics_errors():
                p.step(nstep)
            self._read(i)


class SuiteVecEnv(SlotVecEnv):
    """Slots running a dm_control suite domain: suite physics, suite task, suite resets."""

    def _build(self) -> None:
        self.physics = [self.family.make_physics() for _ in range(self.n)]
        self.suite_tasks = [
            self.family.make_suite_task(np.random.RandomState(0)) for _ in range(self.n)
        ]

    def _apply_task(self, slot: int, task_id: int) -> None:
        p = self.physics[slot]
        apply_params(p.model.ptr, p.data.ptr, self.family.nominal, self.family.task_params(task_id))

    def _reset_slots(self, rng: np.random.Generator, slots: np.ndarray) -> None:
        """The suite task's `initialize_episode`, seeded from `rng` (one seed per reset)."""
        seeds = rng.integers(0, 2**32, size=len(slots))
        for seed, slot in zip(seeds, slots, strict=True):
            slot = int(slot)
            task = self.family.make_suite_task(np.random.RandomState(int(seed)))
            self.suite_tasks[slot] = task
            p = self.physics[slot]
            with p.suppress_physics_errors(), p.reset_context():
                task.initialize_episode(p)
            self._read(slot)

    def _read(self, slot: int) -> None:
        p = self.physics[slot]
        self.family.read_state(p, self.state[slot])
        self.family.read_observation(self.suite_tasks[slot], p, self.extra[slot])

    def _advance(self, ctrl: np.ndarray, slots: np.ndarray) -> None:
        nstep = int(self.family.frame_skip)
        for i in slots.tolist():
            p, task = self.physics[i], self.suite_tasks[i]
            task.before_step(ctrl[i], p)
            with p.suppress_physics_errors():
                p.step(nstep)
            task.after_step(p)
            self._read(i)


class DmControlBackend:
    """Builds dm_control-backed envs for MuJoCo families and the dm_control suite ones."""

    Config: ClassVar[type] = DmControlConfig
    name = "dm-control"
    family_protocol: ClassVar[type | None] = MujocoFamily  # what a family must implement here

    def __init__(self, cfg: DmControlConfig | None = None) -> None:
        self.cfg = cfg or DmControlConfig()

    def make(self, family: Any, n_slots: int) -> SlotVecEnv:
        check_pairing(self.name, family)
        if hasattr(family, "make_suite_task"):
            return SuiteVecEnv(family, n_slots)
        return DmControlVecEnv(family, n_slots)


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Backend] = DmControlBackend
