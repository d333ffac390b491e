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
    """ "analytic" or "mujoco" when the family's whole state can be set, else None."""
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
        # every slot starts from a valid state: a batched step may leave slots idle (their
        # rollouts not started), which must still hold a state the simulator accepts
        self.env.reset(np.random.default_rng(0))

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

    def obs(self) -> np.ndarray:
        """`[n, obs_dim]` the observations of the slots."""
        if self.kind == "analytic":
            return np.asarray(self.family.observe(self.env.state))
        return np.asarray(self.family.observe(self.env.state, self.env.extra))

    def policy_input(self, policy: Any) -> np.ndarray:
        """What `policy` reads: observations (`policy.uses_obs`) or family states."""
        return self.obs() if getattr(policy, "uses_obs", False) else self.state()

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
    a terminal state is 0). The K × n rollouts share the simulator's slots: a slot whose
    rollout ends takes the next one at once (its task and state set), so every batched
    step advances `sim.n` live rollouts until the queue runs dry; rollouts are queued
    sorted by task, so that few slots change physics. `progress(done, total)` is called
    every 50 steps.
    """
    import time

    t0 = time.perf_counter()
    n = len(task_ids)
    task_ids = np.asarray(task_ids, dtype=np.int64)
    order = np.argsort(task_ids, kind="stable")
    query = np.repeat(order, k)  # rollout r estimates V of query[r]
    total = len(query)
    returns = np.zeros(total)
    steps = 0
    ns = sim.n
    roll = np.full(ns, -1, dtype=np.int64)  # the rollout each slot runs (-1: none)
    age = np.zeros(ns, dtype=np.int64)
    disc = np.ones(ns)
    tasks = np.array(sim.task_ids, dtype=np.int64)
    nxt = 0  # the next rollout to start
    done_count = 0
    scale, gamma, length = float(spec.reward_scale), float(spec.gamma), int(spec.length)

    def fill(free: np.ndarray) -> None:
        nonlocal nxt
        take = free[: max(0, min(len(free), total - nxt))]
        if not len(take):
            return
        r = np.arange(nxt, nxt + len(take))
        nxt += len(take)
        roll[take] = r
        age[take] = 0
        disc[take] = 1.0
        tasks[take] = task_ids[query[r]]
        sim.set_tasks(tasks)
        sim.set_state(full_states[query[r]], take)

    fill(np.arange(ns))
    it = 0
    while True:
        active = roll >= 0
        if not active.any():
            break
        action = policy.sample(tasks, sim.policy_input(policy), rng)
        out = sim.step(action, active)
        r = out.dense_reward if spec.dense else out.reward
        live = np.flatnonzero(active)
        np.add.at(returns, roll[live], disc[live] * scale * np.asarray(r)[live])
        steps += len(live)
        disc[live] *= gamma
        age[live] += 1
        end = active & (np.asarray(out.terminated, dtype=bool) | (age >= length))
        ended = np.flatnonzero(end)
        if len(ended):
            done_count += len(ended)
            roll[ended] = -1
            fill(ended)
        it += 1
        if progress is not None and it % 50 == 0:
            progress(done_count, total)
    if progress is not None:
        progress(total, total)
    sums = np.bincount(query, weights=returns, minlength=n)
    sq = np.bincount(query, weights=returns * returns, minlength=n)
    mean = sums / k
    var = np.maximum(sq / k - mean * mean, 0.0) * (k / (k - 1) if k > 1 else 0.0)
    return MCResult(mean, np.sqrt(var), k, total, steps, time.perf_counter() - t0)


_CHILD: dict[str, Any] = {}  # a rollout worker's family and simulator, by family key


def _child_chunk(job: tuple[Any, ...]) -> tuple[np.ndarray, np.ndarray, int, int]:
    key, build_family, n_slots, policy, tasks, full, k, spec, seed = job
    if _CHILD.get("key") != key:
        _CHILD.clear()
        _CHILD.update(key=key, sim=SettableSim(build_family(), int(n_slots)))
    res = mc_values(_CHILD["sim"], policy, tasks, full, k, spec, np.random.default_rng(seed))
    return res.mean, res.std, res.rollouts, res.steps


@dataclass
class RolloutPool:
    """Rollout worker processes and how they build the family (`build_family()`,
    picklable, such as a `functools.partial` of a module-level function; `key` names the
    family: a worker rebuilds its simulator when the key changes)."""

    pool: Any
    workers: int
    key: Any = None
    build_family: Any = None
    n_slots: int = 1

    def close(self) -> None:
        self.pool.terminate()


def rollout_pool(workers: int) -> RolloutPool | None:
    """`workers` spawned processes (None for fewer than 2)."""
    if workers < 2:
        return None
    import multiprocessing

    # spawned, not forked: a fork of a process whose threads (torch's, JAX's) hold locks
    # can deadlock; what a job carries is pickled (the policy, `build_family`, the states)
    return RolloutPool(multiprocessing.get_context("spawn").Pool(int(workers)), int(workers))


def mc_values_parallel(
    sim: SettableSim,
    policy: Any,
    task_ids: np.ndarray,
    full_states: np.ndarray,
    k: int,
    spec: RolloutSpec,
    rng: np.random.Generator,
    progress: Any = None,
    pool: Any = None,
) -> MCResult:
    """`mc_values` over a `rollout_pool`: each worker takes a contiguous share of the
    queries (sorted by task) with its own generator drawn from `rng` (so the values depend
    on the number of workers). Only for numpy policies (a checkpoint's torch policy runs
    in this process); without a pool it is `mc_values` itself."""
    import time

    n = len(task_ids)
    workers = pool.workers if pool is not None else 0
    if pool is None or n < 2 * workers or getattr(policy, "uses_obs", False):
        return mc_values(sim, policy, task_ids, full_states, k, spec, rng, progress)
    t0 = time.perf_counter()
    order = np.argsort(np.asarray(task_ids), kind="stable")
    tasks, full = np.asarray(task_ids)[order], np.asarray(full_states)[order]
    cuts = np.linspace(0, n, workers + 1).round().astype(int)
    seeds = rng.integers(0, 2**63 - 1, size=workers)
    head = (pool.key, pool.build_family, pool.n_slots, policy)
    jobs = [
        (*head, tasks[cuts[w] : cuts[w + 1]], full[cuts[w] : cuts[w + 1]], k, spec, int(seeds[w]))
        for w in range(workers)
    ]
    outs = pool.pool.map(_child_chunk, jobs)
    mean, std = np.empty(n), np.empty(n)
    mean[order] = np.concatenate([o[0] for o in outs])
    std[order] = np.concatenate([o[1] for o in outs])
    if progress is not None:
        progress(n * k, n * k)
    return MCResult(
        mean,
        std,
        k,
        sum(o[2] for o in outs),
        sum(o[3] for o in outs),
        time.perf_counter() - t0,
    )


def choose_k(pilot_std: np.ndarray, spread: float, target: float = 0.02, k_max: int = 256) -> int:
    """The K whose standard error (RMS over queries of std/√K) is `target` of `spread`."""
    if spread <= 0.0 or not np.isfinite(spread):
        return 1
    rms = float(np.sqrt(np.mean(np.square(pilot_std)))) if len(pilot_std) else 0.0
    if rms == 0.0:
        return 1
    return int(min(k_max, max(1, math.ceil((rms / (target * spread)) ** 2))))
