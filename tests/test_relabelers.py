"""Relabelers (return, air, htr, hfr) on hand-built trajectories, against direct computations."""

from __future__ import annotations

import io
from dataclasses import MISSING, fields
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from omegaconf import OmegaConf

from drat_cli.api import Relabeler, TaskSet, TransferBatch, TransferMode
from drat_cli.buffers import TaskBuffers, transition_fields
from drat_cli.envs.point_robot import (
    PointRobot,
    PointRobotConfig,
    SparsePointRobot,
    SparsePointRobotConfig,
)
from drat_cli.relabel.air import AIRRelabel, air_choice
from drat_cli.relabel.episodes import reward_matrix
from drat_cli.relabel.hfr import KEPT, HFRRelabel, logsumexp
from drat_cli.relabel.htr import HTRRelabel
from drat_cli.relabel.none import NoRelabel
from drat_cli.relabel.returns import ReturnRelabel

REGISTRY = Path(__file__).resolve().parents[1] / "registry" / "relabelers"
CLASSES = {"return": ReturnRelabel, "air": AIRRelabel, "htr": HTRRelabel, "hfr": HFRRelabel}


class Stored:
    """A relabeler with a store of its own: tests `observe` paths into the store (as a base
    adds them to its replay buffers) and `select` from it."""

    def __init__(self, rel, store: TaskBuffers | None = None, n_tasks: int = 8) -> None:
        self.rel, self.store, self.n_tasks = rel, store, n_tasks

    def observe(self, task: int, path: dict) -> None:
        if self.store is None:
            obs_dim, act_dim = path["obs"].shape[-1], path["action"].shape[-1]
            fields = transition_fields(obs_dim, path["state"].shape[-1], act_dim)
            self.store = TaskBuffers(self.n_tasks, fields, 100_000)
        self.store.add_path(task, path)

    def select(self, family, train_ids, rng, critic):
        return self.rel.select(family, self.store, train_ids, rng, critic)

    def window(self, family):
        """The trajectories the relabeler selects from, oldest first."""
        return self.rel.recent(self.store, family)

    def window_slots(self) -> np.ndarray:
        """Where HFR keeps its decisions about the window's trajectories."""
        return self.store.recent_episodes(self.rel.window) % self.rel.window

    def __getattr__(self, name):
        return getattr(self.rel, name)


# -- hand-built data --------------------------------------------------------------------
class LinearFamily:
    """Task k's reward is `scale[k] · s'[k] + offset`: returns are hand-checkable sums."""

    name = "linear"
    sparse = False
    shared_reward = False
    action_dim = 1

    def __init__(self, scales, horizon: int = 4, shared: bool = False, offset: float = 0.0):
        self.scales = np.asarray(scales, dtype=np.float64)
        n = len(self.scales)
        self.obs_dim = self.state_dim = n
        self.max_path_length = horizon
        self.tasks = TaskSet(goals=np.zeros((n, 0)))
        self.train_ids = np.arange(n)
        self.shared, self.offset = shared, offset

    def reward(self, task_ids, state, action, next_state, dense=False):
        task_ids = np.asarray(task_ids)
        shape = np.broadcast_shapes(task_ids.shape, next_state.shape[:-1])
        ti = np.broadcast_to(task_ids, shape)
        ns = np.broadcast_to(next_state, (*shape, next_state.shape[-1]))
        coord = np.zeros_like(ti) if self.shared else ti
        x = np.take_along_axis(ns, coord[..., None], axis=-1)[..., 0]
        return self.scales[ti] * x + self.offset


def make_path(next_state, rng: np.random.Generator, action_dim: int = 2) -> dict:
    """A path through the given next states (state_0 = 0), with random actions and log-probs."""
    ns = np.asarray(next_state, dtype=np.float64)
    state = np.concatenate([np.zeros_like(ns[:1]), ns[:-1]])
    length = len(ns)
    action = rng.uniform(-1, 1, size=(length, action_dim)).astype(np.float32)
    return {
        "obs": state.astype(np.float32),
        "action": action,
        "pre_tanh_action": np.arctanh(np.clip(action, -0.99, 0.99)),
        "next_obs": ns.astype(np.float32),
        "state": state,
        "next_state": ns,
        "reward": np.zeros(length, np.float32),
        "dense_reward": np.zeros(length, np.float32),
        "terminal": np.zeros(length, bool),
        "behaviour_logp": rng.normal(size=length).astype(np.float32),
        "step": np.arange(length, dtype=np.int32),
    }


def constant_path(x, length: int, rng: np.random.Generator) -> dict:
    return make_path(np.tile(np.asarray(x, dtype=np.float64), (length, 1)), rng, action_dim=1)


def walk_path(family, rng: np.random.Generator, length: int | None = None) -> dict:
    """A random walk of the point robot (its real dynamics)."""
    length = length or family.max_path_length
    steps = 0.1 * rng.uniform(-1, 1, size=(length, 2))
    return make_path(np.cumsum(steps, axis=0) + rng.uniform(-0.5, 0.5, size=2), rng)


def point_robot(sparse: bool = False, n_train: int = 4):
    if sparse:
        return SparsePointRobot(SparsePointRobotConfig(n_train_tasks=n_train, n_test_tasks=1))
    return PointRobot(PointRobotConfig(n_train_tasks=n_train, n_test_tasks=1))


def fill(relabeler, family, rng, per_task: int = 3, short_every: int = 4) -> None:
    """A few random walks per train task, some cut short (early termination)."""
    i = 0
    for _ in range(per_task):
        for task in family.train_ids:
            length = 7 if i % short_every == 1 else None
            relabeler.observe(int(task), walk_path(family, rng, length))
            i += 1


class CountingFamily:
    """Wraps a family and counts reward calls by kind."""

    def __init__(self, family) -> None:
        self.inner = family
        self.calls = {"reward": 0, "dense": 0, "goals": 0, "goals_dense": 0}

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def reward(self, task_ids, state, action, next_state, dense=False):
        self.calls["dense" if dense else "reward"] += 1
        return self.inner.reward(task_ids, state, action, next_state, dense)

    def reward_for_goals(self, goals, state, action, next_state, dense=False):
        self.calls["goals_dense" if dense else "goals"] += 1
        return self.inner.reward_for_goals(goals, state, action, next_state, dense)


class StubCritic:
    """A CriticView whose utility is hand-made: mean valid context reward × (1 + mean start / 2).

    `own_context` draws rewards from its own seeded generator and records what it gave.
    """

    def __init__(self, obs_dim: int = 2, action_dim: int = 2, seed: int = 7) -> None:
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.rng = np.random.default_rng(seed)
        self.utility_calls: list[int] = []
        self.own_given: list[tuple[np.ndarray, np.ndarray]] = []

    @staticmethod
    def value(reward, mask, start_obs) -> np.ndarray:
        r = np.where(mask, reward, 0.0).sum(1) / np.maximum(mask.sum(1), 1)
        return r * (1.0 + 0.5 * start_obs.mean(axis=(1, 2)))

    def utility(self, obs, action, reward, next_obs, mask, start_obs) -> np.ndarray:
        assert obs.shape[:2] == reward.shape == mask.shape == action.shape[:2]
        assert start_obs.shape[0] == obs.shape[0]
        self.utility_calls.append(len(obs))
        return self.value(reward, mask, start_obs)

    def start_obs(self, task_ids, n):
        task_ids = np.asarray(task_ids)
        return np.broadcast_to(0.5 * task_ids[:, None, None], (len(task_ids), n, self.obs_dim))

    def own_context(self, task_ids, n):
        k = len(task_ids)
        reward = self.rng.normal(size=(k, n))
        self.own_given.append((np.asarray(task_ids).copy(), reward))
        return {
            "obs": np.zeros((k, n, self.obs_dim), np.float32),
            "action": np.zeros((k, n, self.action_dim), np.float32),
            "reward": reward,
            "next_obs": np.zeros((k, n, self.obs_dim), np.float32),
        }


def assert_batch_rewards(batch: TransferBatch, family) -> None:
    """Relabelled rewards equal the family's reward under the target task on valid steps."""
    for m in range(len(batch)):
        v = batch.valid[m]
        args = (batch.state[m, v], batch.action[m, v], batch.next_state[m, v])
        want = family.reward(np.array(batch.target_task[m]), *args)
        np.testing.assert_allclose(batch.reward[m, v], want, rtol=1e-6, atol=1e-6)
        dense = family.reward(np.array(batch.target_task[m]), *args, dense=True)
        np.testing.assert_allclose(batch.dense_reward[m, v], dense, rtol=1e-6, atol=1e-6)
        assert not batch.reward[m, ~v].any() and not batch.terminal[m, ~v].any()


def batch_key(batch: TransferBatch) -> list[tuple]:
    return [
        (int(t), int(s), batch.behaviour_logp[m, 0].item())
        for m, (t, s) in enumerate(zip(batch.target_task, batch.source_task, strict=True))
    ]


def assert_same_batch(a: TransferBatch | None, b: TransferBatch | None) -> None:
    assert (a is None) == (b is None)
    if a is None:
        return
    for f in fields(TransferBatch):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x is None:
            assert y is None
        else:
            np.testing.assert_array_equal(x, y, err_msg=f.name)


# -- return -----------------------------------------------------------------------------
def test_return_picks_top_k_by_return_from_other_tasks():
    rng = np.random.default_rng(0)
    family = CountingFamily(LinearFamily([1.0, 1.0, 1.0], shared=True))
    rel = Stored(ReturnRelabel(ReturnRelabel.Config(top_k=2)))
    values = {0: [5.0, 1.0], 1: [4.0, 2.0, 3.0], 2: [9.0, 0.5]}  # s'[0] per trajectory
    for task, vs in values.items():
        for v in vs:
            rel.observe(task, constant_path([v, 0.0, 0.0], 4, rng))
    rel.observe(1, constant_path([4.0, 0.0, 0.0], 4, rng))  # tie with an older 4.0 of task 1
    batch = rel.select(family, family.train_ids, rng, None)
    assert family.calls == {"reward": 1, "dense": 0, "goals": 0, "goals_dense": 0}
    got = {j: [] for j in range(3)}
    for m in range(len(batch)):
        got[int(batch.target_task[m])].append(
            (int(batch.source_task[m]), batch.next_state[m, 0, 0])
        )
    assert got[0] == [(2, 9.0), (1, 4.0)]
    assert got[1] == [(2, 9.0), (0, 5.0)]
    assert got[2] == [(0, 5.0), (1, 4.0)]
    # the tie between the two 4.0s of task 1 goes to the more recent one (the last observed)
    last_logp = rel.window(family).data["behaviour_logp"][-1]
    tied = [m for m in range(len(batch)) if batch.next_state[m, 0, 0] == 4.0]
    for m in tied:
        np.testing.assert_array_equal(batch.behaviour_logp[m], last_logp)
    np.testing.assert_allclose(batch.reward.sum(1), [4 * v for _, v in sum(got.values(), [])])


def test_returns_count_valid_steps_only():
    rng = np.random.default_rng(0)
    family = LinearFamily([1.0, 1.0], shared=True, offset=-1.0)  # padding would score -1
    rel = Stored(ReturnRelabel(ReturnRelabel.Config(top_k=1)))
    short = constant_path([3.0, 0.0], 2, rng)  # return 2 · (3 − 1) = 4
    rel.observe(0, short)
    rel.observe(0, constant_path([1.8, 0.0], 4, rng))  # return 4 · 0.8 = 3.2
    batch = rel.select(family, family.train_ids, rng, None)
    assert batch.target_task.tolist() == [1]
    np.testing.assert_array_equal(batch.behaviour_logp[0, :2], short["behaviour_logp"])
    assert batch.reward[0].sum() == pytest.approx(4.0)


def test_transfer_batch_carries_relabelled_rewards_logps_sources_and_masks():
    rng = np.random.default_rng(1)
    family = point_robot(sparse=True, n_train=3)
    # trajectories that pass through the goals, so the sparse reward is not all zero
    paths = []
    for task in family.train_ids:
        for goal in family.tasks.goals[family.train_ids]:
            length = int(rng.integers(5, family.max_path_length + 1))
            ns = np.linspace(np.zeros(2), goal, length)
            paths.append((int(task), make_path(ns, rng)))
    rel = Stored(ReturnRelabel(ReturnRelabel.Config(top_k=4)))
    for task, path in paths:
        rel.observe(task, path)
    batch = rel.select(family, family.train_ids, rng, None)
    assert len(batch) == 4 * 3 and (batch.reward > 0).any()
    assert (batch.source_task != batch.target_task).all()
    assert_batch_rewards(batch, family)
    assert batch.valid.shape == batch.reward.shape == (len(batch), family.max_path_length)
    by_logp = {p["behaviour_logp"][0].item(): (t, p) for t, p in paths}
    for m in range(len(batch)):
        task, path = by_logp[batch.behaviour_logp[m, 0].item()]
        n = len(path["obs"])
        assert int(batch.source_task[m]) == task
        assert batch.valid[m].tolist() == [True] * n + [False] * (family.max_path_length - n)
        np.testing.assert_array_equal(batch.behaviour_logp[m, :n], path["behaviour_logp"])
        np.testing.assert_array_equal(batch.action[m, :n], path["action"])
        np.testing.assert_array_equal(batch.next_state[m, :n], path["next_state"])
        np.testing.assert_array_equal(batch.pre_tanh_action[m, :n], path["pre_tanh_action"])


# -- air --------------------------------------------------------------------------------
def test_air_relabels_to_the_highest_percentile_not_the_highest_return():
    rng = np.random.default_rng(0)
    family = CountingFamily(LinearFamily([10.0, 1.0, 1.0]))
    rel = Stored(AIRRelabel(AIRRelabel.Config(candidates="per_task", pool_size=0)))
    for _ in range(5):
        rel.observe(0, constant_path([0.9, 0.1, 0.0], 4, rng))
    rel.observe(1, constant_path([0.9, 0.1, 0.0], 4, rng))
    candidate = constant_path([0.5, 0.9, 0.0], 4, rng)
    rel.observe(2, candidate)
    # raw returns of the candidate: 20 under task 0, 3.6 under task 1, 0 under task 2
    returns = np.array([[20.0, 3.6, 0.0]])
    assert returns.argmax() == 0
    batch = rel.select(family, family.train_ids, rng, None)
    assert family.calls["reward"] == 1 and family.calls["dense"] == 0
    pairs = sorted(zip(batch.source_task.tolist(), batch.target_task.tolist(), strict=True))
    # task 2's candidate ranks top under task 1 (cache returns 0.4) but below the fillers'
    # 36 under task 0; task 1's filler ties all others everywhere but beats the candidate
    # under task 0; task 0's candidate ranks best under its own task and stays home.
    assert pairs == [(1, 0), (2, 1)]
    m = batch.source_task.tolist().index(2)
    np.testing.assert_array_equal(batch.behaviour_logp[m], candidate["behaviour_logp"])
    np.testing.assert_allclose(batch.reward[m], 0.9)
    assert_batch_rewards(batch, family.inner)


def test_air_ties_go_to_the_higher_return_then_the_lowest_task():
    cache = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    candidates = np.array(
        [
            [0.5, 0.2, 0.7],  # same percentile everywhere: highest return wins (task 2)
            [0.5, 0.5, 0.5],  # same percentile and return everywhere: lowest task (0)
            [5.0, 0.5, 0.7],  # beats the whole cache under task 0 only
            [0.0, 1.0, 1.0],  # ties 1.0 under tasks 1, 2 (rank 0.75 > 0.25): lowest is 1
        ]
    )
    assert air_choice(candidates, cache).tolist() == [2, 0, 0, 1]


def test_air_candidates_are_each_tasks_most_recent_trajectories():
    rng = np.random.default_rng(0)
    family = LinearFamily([1.0, 1.0])
    rel = Stored(AIRRelabel(AIRRelabel.Config(cache_size=2, candidates_per_task=1)))
    good_for_1 = constant_path([0.0, 5.0], 4, rng)
    rel.observe(0, good_for_1)
    rel.observe(1, constant_path([0.0, 1.0], 4, rng))
    rel.observe(1, constant_path([0.0, 1.0], 4, rng))  # evicts task 0's path from the ring
    batch = rel.select(family, family.train_ids, rng, None)
    assert batch.source_task.tolist() == [0] and batch.target_task.tolist() == [1]
    np.testing.assert_array_equal(batch.behaviour_logp[0], good_for_1["behaviour_logp"])


# -- htr --------------------------------------------------------------------------------
@pytest.mark.parametrize("goal_from", ["final", "random"])
def test_htr_goal_is_a_reached_state_and_rewards_are_recomputed(goal_from):
    rng = np.random.default_rng(2)
    family = CountingFamily(point_robot(sparse=True))
    rel = Stored(HTRRelabel(HTRRelabel.Config(pool_size=16, goal_from=goal_from)))
    fill(rel, family, rng)
    batch = rel.select(family, family.train_ids, rng, None)
    assert rel.mode is TransferMode.HINDSIGHT and len(batch) == 16
    assert family.calls == {"reward": 0, "dense": 0, "goals": 1, "goals_dense": 1}
    assert (batch.target_task == -1).all() and batch.goal.shape == (16, 2)
    assert (batch.valid.sum(1) < family.max_path_length).any()  # short paths are in the pool
    for m in range(len(batch)):
        v = batch.valid[m]
        reached = batch.next_state[m, v, :2]
        if goal_from == "final":
            np.testing.assert_array_equal(batch.goal[m], reached[-1])
        else:
            assert np.any(np.all(reached == batch.goal[m], axis=1))
        args = (batch.state[m, v], batch.action[m, v], batch.next_state[m, v])
        d = np.linalg.norm(batch.next_state[m, v, :2] - batch.goal[m], axis=-1)
        want = np.where(d <= family.cfg.goal_radius, 1.0 - d, 0.0)
        np.testing.assert_allclose(batch.reward[m, v], want, atol=1e-6)
        np.testing.assert_allclose(batch.dense_reward[m, v], -d, atol=1e-6)
        np.testing.assert_allclose(
            batch.reward[m, v], family.reward_for_goals(batch.goal[m], *args), atol=1e-6
        )
        assert not batch.reward[m, ~v].any()
    if goal_from == "final":
        assert (batch.reward[np.arange(16), batch.valid.sum(1) - 1] == 1.0).all()


def test_htr_refuses_families_without_goals_and_bad_keys():
    rel = Stored(HTRRelabel())
    rel.observe(0, constant_path([1.0, 0.0], 4, np.random.default_rng(0)))
    with pytest.raises(ValueError, match="'linear' has no goals"):
        rel.select(LinearFamily([1.0, 1.0]), np.arange(2), np.random.default_rng(0), None)
    with pytest.raises(ValueError, match="goal_from"):
        HTRRelabel(HTRRelabel.Config(goal_from="last"))


# -- hfr --------------------------------------------------------------------------------
def hfr_expected_log_probs(critic: StubCritic, family, rows) -> np.ndarray:
    """log softmax_k(U(τ, k) − log Z_k) computed directly from the stub's records."""
    targets = family.train_ids
    log_z = np.zeros(len(targets))
    own_tasks = np.concatenate([t for t, _ in critic.own_given])
    own_rewards = np.concatenate([r for _, r in critic.own_given])
    for k in targets:
        start = critic.start_obs(np.array([k]), 64)
        u = [
            critic.value(r[None], np.ones((1, r.size), bool), start)[0]
            for r in own_rewards[own_tasks == k]
        ]
        assert len(u) == 20
        log_z[k] = logsumexp(np.array(u)) - np.log(20)
    d = rows.data
    logits = np.zeros((len(rows), len(targets)))
    for i in range(len(rows)):
        v = rows.valid[i]
        for k in targets:
            r = family.reward(
                np.array(k), d["state"][i, v], d["action"][i, v], d["next_state"][i, v]
            )
            start = critic.start_obs(np.array([k]), 64)
            logits[i, k] = critic.value(r[None], np.ones((1, r.size), bool), start)[0] - log_z[k]
    return logits - logsumexp(logits, axis=1)[:, None]


def test_hfr_distribution_is_softmax_of_utility_minus_log_z():
    rng = np.random.default_rng(3)
    family = CountingFamily(point_robot(n_train=4))
    rel = Stored(HFRRelabel(HFRRelabel.Config(utility_chunk_size=7)))
    fill(rel, family, rng, per_task=2)
    rows = rel.window(family)
    per_step = reward_matrix(family.inner, family.train_ids, rows)
    critic = StubCritic()
    got = rel.task_log_probs(family.inner, family.train_ids, rows, per_step, critic)
    want = hfr_expected_log_probs(critic, family.inner, rows)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert np.exp(got).std() > 0.01  # not a uniform distribution
    total = 4 * 20 + len(rows) * 4  # log Z rows and (τ, k) rows share the chunked calls
    assert critic.utility_calls == [min(7, total - a) for a in range(0, total, 7)]


def test_hfr_sampling_frequencies_match_the_distribution():
    rng = np.random.default_rng(4)
    family = CountingFamily(point_robot(n_train=4))
    rel = Stored(HFRRelabel(HFRRelabel.Config(cache_size=1000, original_prob=0.0)))
    path = walk_path(family, rng)
    n = 800
    for _ in range(n):
        rel.observe(0, path)  # the same trajectory: one distribution, n draws
    critic = StubCritic()
    batch = rel.select(family, family.train_ids, rng, critic)
    assert family.calls["reward"] == 1 and family.calls["dense"] == 0
    assert len(critic.utility_calls) == -(-(4 * 20 + n * 4) // 512)
    rows = rel.window(family).take(np.arange(1))
    p = np.exp(hfr_expected_log_probs(critic, family.inner, rows)[0])
    counts = np.bincount(rel.decision[rel.window_slots()], minlength=4)
    chi2 = float(np.sum((counts - n * p) ** 2 / (n * p)))
    assert chi2 < 16.3, (counts, n * p)  # chi-square 3 dof, p = 0.001
    assert len(batch) == n - counts[0]  # decisions for the own task are not transferred
    assert (batch.source_task == 0).all() and (batch.target_task != 0).all()
    assert_batch_rewards(batch, family.inner)


def test_hfr_keeps_originals_and_decides_each_trajectory_once():
    """relabel.move=false: the transfer set is the window's decisions, the same each select
    until new trajectories arrive (tests/test_hfr_move.py: move=true)."""
    rng = np.random.default_rng(5)
    family = CountingFamily(point_robot(n_train=4))
    rel = Stored(HFRRelabel(HFRRelabel.Config(original_prob=0.5, move=False)))
    fill(rel, family, rng, per_task=50)
    critic = StubCritic()
    first = rel.select(family, family.train_ids, rng, critic)
    kept = np.mean(rel.decision[rel.window_slots()] == KEPT)
    assert abs(kept - 0.5) < 0.1
    assert_batch_rewards(first, family.inner)
    decisions = rel.decision.copy()
    calls = dict(family.calls)
    second = rel.select(family, family.train_ids, rng, critic)  # nothing new: same set
    assert family.calls == calls and len(critic.utility_calls) > 0
    np.testing.assert_array_equal(rel.decision, decisions)
    assert_same_batch(first, second)
    rel.observe(1, walk_path(family, rng))
    rel.select(family, family.train_ids, rng, critic)
    assert family.calls["reward"] <= calls["reward"] + 1
    with pytest.raises(ValueError, match="CriticView"):
        fresh = Stored(HFRRelabel(HFRRelabel.Config(original_prob=0.0)))
        fresh.observe(0, walk_path(family, rng))
        fresh.select(family, family.train_ids, rng, None)


# -- common contract --------------------------------------------------------------------
def make_relabeler(name: str, store: TaskBuffers | None = None, **changes):
    cls = CLASSES[name]
    return Stored(cls(cls.Config(**changes)), store)


def selecting(name: str):
    # AIR keeps all-zero-return (uninformative) sparse trajectories home: use dense rewards
    family = point_robot(sparse=name != "air", n_train=4)
    critic = StubCritic(seed=11) if name == "hfr" else None
    return family, critic


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_state_dict_round_trip_through_torch_load_weights_only(name):
    rng = np.random.default_rng(6)
    family, critic = selecting(name)
    a = make_relabeler(name, cache_size=9)
    fill(a, family, rng, per_task=3)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = make_relabeler(name, a.store, cache_size=9)  # the store is the base's, checkpointed there
    b.load_state_dict(torch.load(buf, weights_only=True))
    for step in range(2):
        ca, cb = (StubCritic(seed=11), StubCritic(seed=11)) if critic else (None, None)
        out_a = a.select(family, family.train_ids, np.random.default_rng(step), ca)
        out_b = b.select(family, family.train_ids, np.random.default_rng(step), cb)
        assert out_a is not None
        assert_same_batch(out_a, out_b)
        a.observe(2, walk_path(family, rng))  # one store: b sees it too
    if name == "hfr":  # the only relabeler with state: decisions about its window
        with pytest.raises(ValueError, match="cache_size"):
            make_relabeler(name, cache_size=10).load_state_dict(a.state_dict())


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_one_vectorised_reward_call_per_kind_per_select(name):
    rng = np.random.default_rng(8)
    inner, critic = selecting(name)
    family = CountingFamily(inner)
    rel = make_relabeler(name, cache_size=9)
    fill(rel, family, rng, per_task=10)
    assert rel.select(family, family.train_ids, rng, critic) is not None
    if name == "htr":
        assert family.calls == {"reward": 0, "dense": 0, "goals": 1, "goals_dense": 1}
    else:
        dense_calls = 1 if inner.sparse else 0  # a dense family's dense reward is its reward
        # AIR's pool: one more call, the pooled trajectories' rewards under their targets
        calls = 2 if name == "air" else 1
        assert family.calls == {
            "reward": calls,
            "dense": dense_calls,
            "goals": 0,
            "goals_dense": 0,
        }


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_plugin_shape_config_and_registry_yaml(name):
    cls = CLASSES[name]
    assert cls.name == name and cls.Config().name == name
    modes = {"htr": TransferMode.HINDSIGHT, "hfr": TransferMode.MOVE}  # hfr: relabel.move
    assert cls.mode is modes.get(name, TransferMode.TRANSFER)
    rel = cls(OmegaConf.structured(cls.Config))  # the config layer's DictConfig works too
    assert rel.mode is cls.mode
    assert isinstance(rel, Relabeler) and isinstance(cls(), Relabeler)
    family, critic = selecting(name)
    empty = TaskBuffers(4, transition_fields(2, 2, 2), 100)
    assert rel.select(family, empty, family.train_ids, np.random.default_rng(0), critic) is None
    # one source for defaults: the Config dataclass; the registry file repeats none of them
    data = yaml.safe_load((REGISTRY / f"{name}.yaml").read_text())
    assert data == {"relabel": {"name": name}}
    assert all(f.default is not MISSING for f in fields(cls.Config))


def test_none_yaml_and_protocol():
    assert yaml.safe_load((REGISTRY / "none.yaml").read_text()) == {"relabel": {"name": "none"}}
    assert NoRelabel.mode is TransferMode.NONE and isinstance(NoRelabel(), Relabeler)


def test_air_keeps_uninformative_trajectories_home():
    """Sparse family, nothing reached yet: every return is 0 under every task, so every
    candidate ties everywhere; the tie goes home and nothing is transferred."""
    rng = np.random.default_rng(3)
    family = point_robot(sparse=True, n_train=4)
    rel = make_relabeler("air")
    for task in family.train_ids:
        rel.observe(int(task), constant_path([5.0, 5.0], family.max_path_length, rng))
    assert rel.select(family, family.train_ids, rng, None) is None


# -- air: Generalized Hindsight's advantage tie-break ---------------------------------------
class ValueCritic(StubCritic):
    """A CriticView with a hand-made V(s0, z_k) = k · 10 + s0[0] (discount, reward scale set)."""

    discount, reward_scale = 0.5, 2.0

    def __init__(self) -> None:
        super().__init__()
        self.value_calls: list[tuple[np.ndarray, np.ndarray]] = []

    def start_values(self, task_ids, start_obs, kind="q"):
        assert kind in ("q", "v")
        self.value_calls.append((np.asarray(task_ids).copy(), np.asarray(start_obs).copy()))
        return 10.0 * np.asarray(task_ids, float)[:, None] + np.asarray(start_obs)[None, :, 0]


def test_air_choice_breaks_percentile_ties_by_the_tie_key_not_the_return():
    cache = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    candidates = np.array([[0.5, 0.2, 0.7], [5.0, 0.5, 0.7]])
    key = np.array([[3.0, 9.0, 1.0], [0.0, 0.0, 9.0]])
    # row 0 ties everywhere: the key picks task 1 (the return would pick task 2); row 1 is
    # alone at the top under task 0, so the key is never asked
    assert air_choice(candidates, cache, None, key).tolist() == [1, 0]
    assert air_choice(candidates, cache).tolist() == [2, 0]


def test_air_advantage_tie_break_on_a_sparse_family_with_nothing_reached():
    """Every return is 0 under every task: the advantage is −V(s0, z_k), so each candidate
    goes to the task of the lowest value, task 0 (V = 10 k + s0[0]); task 0's own candidate
    stays home. With `tie_break: return` they all stay home (the earlier rule)."""
    rng = np.random.default_rng(3)
    family = point_robot(sparse=True, n_train=4)
    rel = make_relabeler("air")
    for task in family.train_ids:
        rel.observe(int(task), constant_path([5.0, 5.0], family.max_path_length, rng))
    critic = ValueCritic()
    batch = rel.select(family, family.train_ids, rng, critic)
    assert sorted(batch.source_task.tolist()) == [1, 2, 3]
    assert batch.target_task.tolist() == [0, 0, 0]
    ((tasks, starts),) = critic.value_calls
    assert tasks.tolist() == sorted(family.train_ids.tolist())
    np.testing.assert_array_equal(starts, 0.0)  # each candidate's first observation (s_0 = 0)
    assert starts.shape == (4, 2)
    home = make_relabeler("air", store=rel.store, tie_break="return")
    assert home.select(family, family.train_ids, rng, critic) is None


def test_air_advantage_is_the_scaled_discounted_return_minus_the_start_value():
    from drat_cli.relabel.air import advantages

    per_step = np.array([[[1.0, 0.0, 2.0]], [[0.0, 4.0, 0.0]]])  # [K=2, N=1, T=3]
    start = np.array([[0.25, 0.0]])
    got = advantages(per_step, start, np.array([0, 1]), ValueCritic())
    # task 0: 2·(1 + 0.25·2) − 0.25 = 2.75; task 1: 2·(0.5·4) − 10.25 = −6.25
    np.testing.assert_allclose(got, [[2.75, -6.25]])


def test_air_refuses_an_unknown_tie_break():
    with pytest.raises(ValueError, match="tie_break='random' must be one of return, advantage"):
        AIRRelabel(AIRRelabel.Config(tie_break="random"))


# -- air: Generalized Hindsight's candidates, pool and min_return ---------------------------
def goal_path(family, task: int, rng: np.random.Generator) -> dict:
    """A path that sits on task `task`'s goal from its second step on (sparse return > 0)."""
    return constant_path(family.tasks.goals[task], family.max_path_length, rng)


def test_air_candidates_all_relabels_every_new_trajectory_once():
    rng = np.random.default_rng(4)
    family = LinearFamily([1.0, 1.0])
    rel = Stored(AIRRelabel(AIRRelabel.Config(pool_size=0)))
    for _ in range(3):  # three new trajectories of task 0 that score best under task 1
        rel.observe(0, constant_path([0.0, 5.0], 4, rng))
    rel.observe(1, constant_path([-1.0, 1.0], 4, rng))  # ranks alike, returns more at home
    batch = rel.select(family, family.train_ids, rng, None)
    assert batch.source_task.tolist() == [0, 0, 0] and batch.target_task.tolist() == [1, 1, 1]
    assert batch.episode.tolist() == [0, 1, 2]
    # nothing new since: no candidate, and without a pool nothing to transfer
    assert rel.select(family, family.train_ids, rng, None) is None
    rel.observe(0, constant_path([0.0, 5.0], 4, rng))
    assert rel.select(family, family.train_ids, rng, None).episode.tolist() == [4]
    per_task = Stored(AIRRelabel(AIRRelabel.Config(candidates="per_task", pool_size=0)), rel.store)
    assert per_task.select(family, family.train_ids, rng, None).episode.tolist() == [4]


def test_air_pool_is_a_fifo_per_target_that_drops_what_the_store_overwrote():
    rng = np.random.default_rng(5)
    family = LinearFamily([1.0, 1.0, 1.0])
    # each task's buffer holds 16 steps: 4 trajectories of 4 steps
    store = TaskBuffers(3, transition_fields(3, 3, 1), 16)
    rel = Stored(AIRRelabel(AIRRelabel.Config(pool_size=2)), store)
    rel.observe(2, constant_path([0.0, 0.0, 1.0], 4, rng))  # stays home: the cache
    ids = []
    for i in range(3):  # task 0's trajectories, best under task 1, each selected in turn
        rel.observe(0, constant_path([0.0, 5.0 + i, 0.0], 4, rng))
        ids.append(store.n_episodes - 1)
        batch = rel.select(family, family.train_ids, rng, None)
        assert batch.target_task.tolist() == [1] * min(i + 1, 2)
        assert batch.episode.tolist() == ids[-2:]  # the 2 newest, oldest first
        assert_batch_rewards(batch, family)
    # one under task 2: its own FIFO; task 1's pool is unchanged
    rel.observe(1, constant_path([0.0, 0.0, 7.0], 4, rng))
    batch = rel.select(family, family.train_ids, rng, None)
    assert list(zip(batch.episode.tolist(), batch.target_task.tolist(), strict=True)) == [
        (ids[1], 1),
        (ids[2], 1),
        (store.n_episodes - 1, 2),
    ]
    # task 0's buffer wraps: its two oldest trajectories are overwritten, ids[1] with them
    for _ in range(3):
        rel.observe(0, constant_path([0.0, 0.0, 0.0], 4, rng))
    batch = rel.select(family, family.train_ids, rng, None)
    assert ids[1] not in batch.episode.tolist() and ids[2] in batch.episode.tolist()
    state = rel.state_dict()
    assert state["pool_episode"].tolist() == batch.episode.tolist()
    assert state["pool_target"].tolist() == batch.target_task.tolist()


def test_air_pool_survives_checkpoint_and_resume_bit_exactly():
    """A relabeler restored from its state_dict (torch.load, weights_only) after two
    selections builds the same next D_j as the one that ran straight through."""
    family, critic = point_robot(n_train=4), ValueCritic()
    rng = np.random.default_rng(9)
    straight = make_relabeler("air", pool_size=3, cache_size=20)
    fill(straight, family, rng, per_task=2)
    resumed = None
    for step in range(4):
        if step == 2:  # checkpoint here, resume in a fresh relabeler on the same store
            buf = io.BytesIO()
            torch.save(straight.state_dict(), buf)
            buf.seek(0)
            resumed = make_relabeler("air", straight.store, pool_size=3, cache_size=20)
            resumed.load_state_dict(torch.load(buf, weights_only=True))
        a = straight.select(family, family.train_ids, np.random.default_rng(step), critic)
        if resumed is not None:
            b = resumed.select(family, family.train_ids, np.random.default_rng(step), critic)
            assert_same_batch(a, b)
            mine, theirs = resumed.state_dict(), straight.state_dict()
            assert mine.keys() == theirs.keys()
            assert all(
                torch.equal(torch.as_tensor(mine[k]), torch.as_tensor(theirs[k])) for k in mine
            )
        assert a is not None
        for task in (0, 3):  # new trajectories between iterations: one store, both see them
            straight.observe(task, walk_path(family, rng))
    assert len(straight.state_dict()["pool_episode"]) > 4  # the pool outgrew one iteration


def test_air_min_return_drops_exactly_the_zero_return_candidates():
    """Sparse family: task 1's extra trajectory sits on task 2's goal (return > 0 there);
    every other candidate reaches nothing (return 0 everywhere) and, by the advantage rule,
    moves to task 0 (the lowest V). `min_return: 0` transfers the one with a return only."""
    rng = np.random.default_rng(2)
    family = point_robot(sparse=True, n_train=4)
    base = make_relabeler("air", pool_size=0)
    for task in family.train_ids:
        base.observe(int(task), constant_path([5.0, 5.0], family.max_path_length, rng))
    base.observe(1, goal_path(family, 2, rng))
    rewarded = base.store.n_episodes - 1
    off = base.select(family, family.train_ids, rng, ValueCritic())
    on = make_relabeler("air", base.store, pool_size=0, min_return=0.0)
    kept = on.select(family, family.train_ids, rng, ValueCritic())
    ret = off.reward.sum(-1)
    assert (ret > 0).sum() == 1 and len(off) == 4  # tasks 1, 2, 3's nothing + the goal one
    assert kept.episode.tolist() == [rewarded] and kept.target_task.tolist() == [2]
    assert kept.reward.sum() > 0
    assert sorted(off.episode[ret == 0].tolist()) == [1, 2, 3]
