"""The simulator's own values: set a task's simulator to a stored state and roll a policy out.

`drat estimate` (docs/estimate.md) judges value targets against Q_j^π and V_j^π computed
here. A `SettableSim` is a batch of simulator slots whose *whole* state can be read and
written: for the analytic families the state itself; for the MuJoCo families the MuJoCo
integration state (`mj_getState(..., mjSTATE_INTEGRATION)`: time, qpos, qvel, act, the
solver's warm start, controls and applied forces), so that a slot set to a state saved
during a trajectory continues it bit for bit (MuJoCo is deterministic). `mc_values`
averages K rollouts of a policy from many (task, state) queries at once, every rollout
one slot of one batched step, with the discount and reward scale of the critic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from drat_cli.api import StepOut


class StateError(ValueError):
    """The family's simulator state cannot be set (no analytic or MuJoCo simulator)."""


def settable_kind(family: Any) -> str | None:
    """"analytic" or "mujoco" when the family's whole state can be set, else None."""
    backends = tuple(getattr(family, "backends", ()))
    if "analytic" in backends and hasattr(family, "analytic_step"):
        return "analytic"
    if "mujoco" in backends and hasattr(family, "model_xml"):
        return "mujoco"
    return None


class SettableSim:
    """`n` slots of a family's simulator with readable and writable full states `[n, S]`."""

    def __init__(self, family: Any, n: int) -> None:
        kind = settable_kind(family)
        if kind is None:
            raise StateError(
                f"env {family.name!r} has no simulator whose state drat can set (it runs on "
                f"{', '.join(getattr(family, 'backends', ())) or 'no backend'}; setting a "
                "state needs the analytic or the mujoco backend)."
            )
        self.family, self.kind, self.n = family, kind, int(n)
        if kind == "analytic":
            from drat_cli.backends.analytic import AnalyticBackend

            self.env: Any = AnalyticBackend().make(family, self.n)
            self.size = int(family.state_dim)
        else:
            import mujoco

            from drat_cli.backends.mujoco import MujocoBackend

            self._mj = mujoco
            self.env = MujocoBackend().make(family, self.n)
            self._spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
            self.size = int(mujoco.mj_stateSize(self.env.models[0], self._spec))
            self._nq, self._nv = int(family.nq), int(family.nv)
        self.task_ids = np.zeros(self.n, dtype=np.int64)

    # -- the family state (what rewards read) inside a full state -------------------------
    def family_state(self, full: np.ndarray) -> np.ndarray:
        """`[..., state_dim]`: qpos and qvel of full MuJoCo states (the state itself else)."""
        if self.kind == "analytic":
            return np.asarray(full)
        return np.asarray(full)[..., 1 : 1 + self._nq + self._nv]  # after mjSTATE_TIME

    def with_family_state(self, full: np.ndarray, state: np.ndarray) -> np.ndarray:
        """Full states `full` with their qpos and qvel replaced by `state` (a copy)."""
        if self.kind == "analytic":
            return np.array(state, dtype=np.float64)
        out = np.array(full, dtype=np.float64)
        out[..., 1 : 1 + self._nq + self._nv] = state
        return out

    # -- slots -------------------------------------------------------------------------
    def set_tasks(self, task_ids: np.ndarray) -> None:
        self.task_ids = np.asarray(task_ids, dtype=np.int64).copy()
        self.env.set_tasks(self.task_ids)

    def reset(self, rng: np.random.Generator) -> None:
        self.env.reset(rng)

    def get_state(self) -> np.ndarray:
        if self.kind == "analytic":
            return np.array(self.env.state, dtype=np.float64)
        out = np.empty((self.n, self.size))
        get, spec = self._mj.mj_getState, self._spec
        for i, (m, d) in enumerate(zip(self.env.models, self.env.datas, strict=True)):
            get(m, d, out[i], spec)
        return out

    def set_state(self, full: np.ndarray, slots: np.ndarray | None = None) -> None:
        """Set slots (all by default) to full states `full[len(slots), S]`."""
        slots = np.arange(self.n) if slots is None else np.asarray(slots, dtype=np.int64)
        full = np.asarray(full, dtype=np.float64)
        if self.kind == "analytic":
            self.env.state[slots] = full
            return
        env, put, spec = self.env, self._mj.mj_setState, self._spec
        for k, i in enumerate(slots.tolist()):
            put(env.models[i], env.datas[i], full[k], spec)
            env._read(i)
        env._needs_reset[slots] = False

    def state(self) -> np.ndarray:
        """`[n, state_dim]` the family states of the slots."""
        return np.array(self.env.state, dtype=np.float64)

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepOut:
        return self.env.step(actions, active)


@dataclass(frozen=True)
class RolloutSpec:
    """How a value is rolled out: discount, reward scale and field, length, batch."""

    gamma: float
    reward_scale: float
    dense: bool  # the critic learns the dense reward (base.critic_reward: dense)
    length: int  # L: steps per rollout (the discounted tail past L is the truncation)
    batch: int = 2048  # slots stepped together

    @staticmethod
    def length_for(gamma: float, tol: float = 0.01, cap: int = 2000) -> int:
        """The smallest L with γ^L ≤ tol (the truncated tail weighs at most tol of the whole)."""
        if gamma <= 0.0:
            return 1
        if gamma >= 1.0:
            return cap
        return max(1, min(cap, math.ceil(math.log(tol) / math.log(gamma))))


@dataclass
class MCResult:
    mean: np.ndarray  # [n] the average discounted return of each query
    std: np.ndarray  # [n] the spread of its K returns (0 at K = 1)
    k: int
    rollouts: int
    steps: int  # env steps taken (slot steps of live slots)
    seconds: float


def mc_values(
    sim: SettableSim,
    policy: Any,
    task_ids: np.ndarray,
    full_states: np.ndarray,
    k: int,
    spec: RolloutSpec,
    rng: np.random.Generator,
    progress: Any = None,
) -> MCResult:
    """V_j^π of `full_states[n]` under tasks `task_ids[n]`: the mean of `k` rollouts each.

    Every rollout runs `spec.length` steps or until the family terminates it (the value of
    a terminal state is 0); the K × n rollouts run `spec.batch` slots at a time, queries
    sorted by task so that few slots change physics between chunks. `sim` must have at
    least `min(spec.batch, k·n)` slots. `progress(done, total)` is called after each chunk.
    """
    import time

    t0 = time.perf_counter()
    n = len(task_ids)
    order = np.argsort(np.asarray(task_ids), kind="stable")
    query = np.repeat(order, k)
    total = len(query)
    returns = np.zeros(total)
    steps = 0
    family = sim.family
    for start in range(0, total, sim.n):
        idx = query[start : start + sim.n]
        m = len(idx)
        tasks = np.asarray(task_ids)[idx]
        if m < sim.n:  # the last chunk: fill the other slots with copies, stepped never
            tasks = np.concatenate([tasks, np.full(sim.n - m, tasks[-1])])
        sim.set_tasks(tasks)
        states = full_states[idx]
        if m < sim.n:
            states = np.concatenate([states, np.repeat(states[-1:], sim.n - m, axis=0)])
        sim.set_state(states)
        alive = np.zeros(sim.n, dtype=bool)
        alive[:m] = True
        ret = np.zeros(sim.n)
        disc = 1.0
        for _ in range(spec.length):
            state = sim.state()
            action = policy.sample(tasks, state, rng)
            out = sim.step(action, alive)
            r = out.dense_reward if spec.dense else out.reward
            ret += np.where(alive, disc * spec.reward_scale * r, 0.0)
            steps += int(alive.sum())
            alive &= ~np.asarray(out.terminated, dtype=bool)
            disc *= spec.gamma
            if not alive.any():
                break
        returns[start : start + m] = ret[:m]
        if progress is not None:
            progress(min(start + m, total), total)
    sums = np.bincount(query, weights=returns, minlength=n)
    sq = np.bincount(query, weights=returns * returns, minlength=n)
    mean = sums / k
    var = np.maximum(sq / k - mean * mean, 0.0) * (k / (k - 1) if k > 1 else 0.0)
    del family
    return MCResult(mean, np.sqrt(var), k, total, steps, time.perf_counter() - t0)


def choose_k(
    pilot_std: np.ndarray, spread: float, target: float = 0.02, k_max: int = 256
) -> int:
    """The K whose standard error (RMS over queries of std/√K) is `target` of `spread`."""
    if spread <= 0.0 or not np.isfinite(spread):
        return 1
    rms = float(np.sqrt(np.mean(np.square(pilot_std)))) if len(pilot_std) else 0.0
    if rms == 0.0:
        return 1
    return int(min(k_max, max(1, math.ceil((rms / (target * spread)) ** 2))))
