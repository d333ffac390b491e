"""The `mujoco` backend: native MuJoCo bindings, one MjModel/MjData per slot.

The nominal MJCF is compiled once and copied per slot, so each slot can carry its own
task's physics. One `step` call advances every slot with `mj_step(nstep=frame_skip)` in a
plain loop and copies qpos/qvel into a preallocated state array; rewards, terminations
and observations are then computed once for the whole batch. (Threads and
`mujoco.rollout` were not worth their overhead at PEARL's 10-slot batches on small
models; see bench/bench_backends.py.)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import Backend, MujocoFamily
from drat_cli.backends.slots import SlotVecEnv, check_pairing
from drat_cli.envs.rand_params import apply_params


@dataclass
class MujocoConfig:
    pass


class MujocoVecEnv(SlotVecEnv):
    """Slots backed by native `mujoco.MjModel` / `mujoco.MjData` pairs."""

    def _build(self) -> None:
        import mujoco

        self._mj_step = mujoco.mj_step
        self._mj_forward = mujoco.mj_forward
        self._mj_reset = mujoco.mj_resetData
        base = mujoco.MjModel.from_xml_string(self.family.model_xml(), self.family.model_assets())
        self.models = [copy.deepcopy(base) for _ in range(self.n)]
        self.datas = [mujoco.MjData(m) for m in self.models]
        self._nq = int(base.nq)
        self._nqv = int(base.nq + base.nv)
        # per slot (model, data, ctrl, qpos, qvel): the arrays are views of the MjData's
        # memory, fetched once (each attribute access builds a new numpy wrapper)
        self._slots = [
            (m, d, d.ctrl, d.qpos, d.qvel) for m, d in zip(self.models, self.datas, strict=True)
        ]

    def _apply_task(self, slot: int, task_id: int) -> None:
        apply_params(
            self.models[slot],
            self.datas[slot],
            self.family.nominal,
            self.family.task_params(task_id),
        )

    def _set_state(self, slot: int, qpos: np.ndarray, qvel: np.ndarray) -> None:
        m, d = self.models[slot], self.datas[slot]
        self._mj_reset(m, d)
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        self._mj_forward(m, d)
        self._read(slot)

    def _read(self, slot: int) -> None:
        d = self.datas[slot]
        self.state[slot, : self._nq] = d.qpos
        self.state[slot, self._nq : self._nqv] = d.qvel
        if self.family.n_obs_extra:
            self.family.obs_extra(self.models[slot], d, self.extra[slot])

    def _advance(self, ctrl: np.ndarray, slots: np.ndarray) -> None:
        step, nstep = self._mj_step, int(self.family.frame_skip)
        nq, nqv, state = self._nq, self._nqv, self.state
        models, datas, views = self.models, self.datas, self._slots
        for i in slots.tolist():
            m, d, d_ctrl, d_qpos, d_qvel = views[i]
            d_ctrl[:] = ctrl[i]
            step(m, d, nstep)
            row = state[i]
            row[:nq] = d_qpos
            row[nq:nqv] = d_qvel
        if self.family.n_obs_extra:
            for i in slots.tolist():
                self.family.obs_extra(models[i], datas[i], self.extra[i])


class MujocoBackend:
    """Builds `MujocoVecEnv`s for families that list "mujoco" among their backends."""

    Config: ClassVar[type] = MujocoConfig
    name = "mujoco"
    family_protocol: ClassVar[type | None] = MujocoFamily  # what a family must implement here

    def __init__(self, cfg: MujocoConfig | None = None) -> None:
        self.cfg = cfg or MujocoConfig()

    def make(self, family: Any, n_slots: int) -> MujocoVecEnv:
        check_pairing(self.name, family)
        return MujocoVecEnv(family, n_slots)


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Backend] = MujocoBackend
