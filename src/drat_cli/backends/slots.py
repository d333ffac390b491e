"""Bookkeeping shared by the MuJoCo-based backends: tasks per slot, resets, step outputs.

A subclass owns one simulator per slot and implements three per-slot operations
(`_apply_task`, `_set_state`, `_advance`); everything that touches the family's rewards,
terminations and observations happens here, vectorised over slots, so both backends
compute them identically and `family.reward(task, s, a, s')` is the stepping reward.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drat_cli.api import StepOut


def check_pairing(backend: str, family: Any) -> None:
    """Raise a one-paragraph ValueError when `family` cannot run on `backend`."""
    if backend in getattr(family, "backends", ()):
        return
    valid = ", ".join(getattr(family, "backends", ())) or "none"
    raise ValueError(
        f"env {family.name!r} does not run on the {backend!r} backend (the family does not "
        f"list it among its simulators). Backends that run {family.name!r}: {valid}. "
        f"Choose one with `env.backend=<name>` (or `--backend <name>`), or leave it empty "
        f"for the family's default ({valid.split(', ')[0]})."
    )


class SlotVecEnv:
    """`n` slots, each with its own simulator, stepped together by one `step` call.

    Slots start on task 0. `set_tasks` applies the new tasks' physics at once (only to
    slots whose task changed); `mj_setConst` disturbs the simulator state, so those slots
    must be reset before the next `step`, which refuses otherwise (as before the first
    reset) rather than step from a stale state.
    """

    def __init__(self, family: Any, n_slots: int) -> None:
        self.family = family
        self.n = int(n_slots)
        if self.n < 1:
            raise ValueError(f"a vectorised env needs at least one slot, got {self.n}.")
        self.state = np.zeros((self.n, family.state_dim))
        self.extra = np.zeros((self.n, family.n_obs_extra))
        self.task_ids = np.full(self.n, -1, dtype=np.int64)
        self._needs_reset = np.ones(self.n, dtype=bool)
        self._build()
        self.set_tasks(np.zeros(self.n, dtype=np.int64))

    # -- per-slot operations of the simulator -----------------------------------------
    def _build(self) -> None:
        raise NotImplementedError

    def _apply_task(self, slot: int, task_id: int) -> None:
        raise NotImplementedError

    def _set_state(self, slot: int, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Reset the slot's simulator to (qpos, qvel); refresh `state[slot]`, `extra[slot]`."""
        raise NotImplementedError

    def _advance(self, ctrl: np.ndarray, slots: np.ndarray) -> None:
        """Step the `slots` one environment step with `ctrl[n, nu]`; refresh their state and
        extra (the other slots stay as they are)."""
        raise NotImplementedError

    def _reset_slots(self, rng: np.random.Generator, slots: np.ndarray) -> None:
        qpos, qvel = self.family.initial_qpos_qvel(rng, len(slots))
        for k, slot in enumerate(slots):
            self._set_state(int(slot), qpos[k], qvel[k])

    # -- VecEnv protocol --------------------------------------------------------------
    def set_tasks(self, task_ids: np.ndarray) -> None:
        task_ids = np.asarray(task_ids, dtype=np.int64)
        if task_ids.shape != (self.n,):
            raise ValueError(f"set_tasks needs {self.n} task ids, got shape {task_ids.shape}")
        n_tasks = len(self.family.tasks)
        if task_ids.min() < 0 or task_ids.max() >= n_tasks:
            raise ValueError(f"task ids must lie in [0, {n_tasks}), got {task_ids.tolist()}")
        changed = np.flatnonzero(task_ids != self.task_ids)
        for slot in changed:
            self._apply_task(int(slot), int(task_ids[slot]))
        self._needs_reset[changed] = True
        self.task_ids = task_ids.copy()

    def reset(
        self, rng: np.random.Generator, slots: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        slots = np.arange(self.n) if slots is None else np.asarray(slots, dtype=np.int64)
        if len(slots):
            self._reset_slots(rng, slots)
            self._needs_reset[slots] = False
        return self.family.observe(self.state, self.extra), self.state.copy()

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepOut:
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.n, self.family.action_dim):
            raise ValueError(
                f"step needs actions of shape {(self.n, self.family.action_dim)}, "
                f"got {actions.shape}"
            )
        if np.count_nonzero(self._needs_reset):  # cheaper than .any() on a few slots
            raise RuntimeError(
                f"slots {np.flatnonzero(self._needs_reset).tolist()} have a new task (or were "
                "never reset); reset them before stepping."
            )
        state = self.state.copy()
        slots = np.arange(self.n) if active is None else np.flatnonzero(active)
        self._advance(self.family.action_to_ctrl(actions), slots)
        next_state = self.state.copy()
        family = self.family
        reward = family.reward(self.task_ids, state, actions, next_state)
        dense = (
            family.reward(self.task_ids, state, actions, next_state, dense=True)
            if family.sparse
            else reward
        )
        return StepOut(
            obs=family.observe(next_state, self.extra),
            state=next_state,
            reward=reward,
            dense_reward=dense,
            terminated=family.terminated(next_state),
        )
