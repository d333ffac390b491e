"""Task families with MuJoCo dynamics: task sampling, rewards, terminations, registry YAML."""

from __future__ import annotations

import copy
import dataclasses
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest
import yaml

from drat_cli.api import TaskFamily, TaskSet
from drat_cli.backends.dm_control import DmControlBackend
from drat_cli.backends.mujoco import MujocoBackend
from drat_cli.envs.dmc_suite import DmcCheetahRunParams, DmcWalkerWalkParams
from drat_cli.envs.locomotion import (
    AntGoalParamsSparse,
    HopperParams,
    HumanoidGoalParamsSparse,
    WalkerParams,
)
from drat_cli.envs.point_mass import PointRobotGoalParamsSparse, PointRobotParams
from drat_cli.envs.rand_params import PARAM_BASES

MUJOCO_FAMILIES = [
    PointRobotParams,
    PointRobotGoalParamsSparse,
    HopperParams,
    WalkerParams,
    AntGoalParamsSparse,
    HumanoidGoalParamsSparse,
]
DMC_FAMILIES = [DmcWalkerWalkParams, DmcCheetahRunParams]
ALL_FAMILIES = MUJOCO_FAMILIES + DMC_FAMILIES
GOAL_FAMILIES = [
    PointRobotParams,
    PointRobotGoalParamsSparse,
    AntGoalParamsSparse,
    HumanoidGoalParamsSparse,
]
REGISTRY = Path(__file__).resolve().parents[1] / "registry" / "envs"
PEARL_KEYS = {
    "num_initial_steps",
    "num_tasks_sample",
    "num_steps_prior",
    "num_steps_posterior",
    "num_extra_rl_steps_posterior",
    "num_train_steps_per_itr",
    "meta_batch",
    "batch_size",
    "embedding_batch_size",
    "num_evals",
    "num_steps_per_eval",
    "num_exp_traj_eval",
    "discount",
    "reward_scale",
    "kl_lambda",
    "use_next_obs_in_context",
}

_CACHE: dict[type, TaskFamily] = {}


def family(cls):
    if cls not in _CACHE:
        _CACHE[cls] = cls()
    return _CACHE[cls]


def make_env(fam, n):
    backend = DmControlBackend() if fam.backends == ("dm-control",) else MujocoBackend()
    return backend.make(fam, n)


def rollout(fam, task_ids, steps, seed=0):
    """States, actions, next states and step outputs of random actions from a seeded reset."""
    env = make_env(fam, len(task_ids))
    env.set_tasks(np.asarray(task_ids))
    _, state = env.reset(np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    rows = []
    for _ in range(steps):
        action = rng.uniform(-1, 1, size=(env.n, fam.action_dim))
        out = env.step(action)
        rows.append((state, action, out))
        state = out.state
    return rows


@pytest.mark.parametrize("cls", ALL_FAMILIES, ids=lambda c: c.name)
def test_family_meets_protocol_and_sizes(cls):
    fam = family(cls)
    assert isinstance(fam, TaskFamily)
    assert fam.cfg.name == fam.name
    assert len(fam.train_ids) == fam.cfg.n_train_tasks
    assert len(fam.test_ids) == fam.cfg.n_test_tasks
    out = rollout(fam, [0], 1)[0][2]
    assert out.obs.shape == (1, fam.obs_dim)
    assert out.state.shape == (1, fam.state_dim)
    info = fam.describe()
    for key in ("obs_dim", "action_dim", "horizon", "reward", "varying parameters", "timestep"):
        assert key in info
    assert all(name in info["varying parameters"] for name in PARAM_BASES)


@pytest.mark.parametrize("cls", ALL_FAMILIES, ids=lambda c: c.name)
def test_multipliers_follow_rand_param_rule(cls):
    fam = family(cls)
    lim = fam.cfg.log_scale_limit
    n = len(fam.tasks)
    for name, base in PARAM_BASES.items():
        mult = fam.tasks.params[name]
        assert mult.shape == (n, *fam.nominal[name].shape)
        assert mult.min() >= base**-lim and mult.max() <= base**lim
        # per element independent and spread over the whole range
        exps = np.log(mult) / np.log(base)
        assert exps.min() < -0.8 * lim and exps.max() > 0.8 * lim
        flat = exps.reshape(n, -1)
        if flat.shape[1] > 1:
            assert abs(np.corrcoef(flat[:, 0], flat[:, 1])[0, 1]) < 0.5


@pytest.mark.parametrize(
    "cls", [PointRobotParams, HopperParams, AntGoalParamsSparse], ids=lambda c: c.name
)
def test_task_seed_fixes_tasks_and_splits_are_disjoint(cls):
    a, b = cls(), cls()
    c = cls(cls.Config(task_seed=7))
    for name in PARAM_BASES:
        np.testing.assert_array_equal(a.tasks.params[name], b.tasks.params[name])
        assert not np.allclose(a.tasks.params[name], c.tasks.params[name])
    np.testing.assert_array_equal(a.tasks.goals, b.tasks.goals)

    def rows(ids):
        parts = [a.tasks.params[k][ids].reshape(len(ids), -1) for k in PARAM_BASES]
        return {tuple(r) for r in np.concatenate(parts + [a.tasks.goals[ids]], axis=1)}

    assert not rows(a.train_ids) & rows(a.test_ids)
    assert set(a.train_ids) | set(a.test_ids) == set(range(len(a.tasks)))


def test_goal_distributions():
    dense = family(PointRobotParams).tasks.goals
    assert np.all(np.abs(dense) <= 1) and dense.std() > 0.4
    for cls, radius in [
        (PointRobotGoalParamsSparse, 1.0),
        (AntGoalParamsSparse, 2.0),
        (HumanoidGoalParamsSparse, 2.0),
    ]:
        goals = family(cls).tasks.goals
        np.testing.assert_allclose(np.linalg.norm(goals, axis=1), radius)
        assert np.all(goals[:, 1] >= -1e-12)
    assert family(HopperParams).tasks.goals.shape == (len(family(HopperParams).tasks), 0)


@pytest.mark.parametrize("cls", ALL_FAMILIES, ids=lambda c: c.name)
def test_reward_function_equals_stepping_reward(cls):
    fam = family(cls)
    ids = np.array([0, 1, 2])
    for state, action, out in rollout(fam, ids, 40):
        np.testing.assert_array_equal(fam.reward(ids, state, action, out.state), out.reward)
        dense = fam.reward(ids, state, action, out.state, dense=True)
        np.testing.assert_array_equal(dense, out.dense_reward)
        np.testing.assert_array_equal(fam.terminated(out.state), out.terminated)
        if not fam.sparse:
            np.testing.assert_array_equal(out.reward, out.dense_reward)


@pytest.mark.parametrize("cls", ALL_FAMILIES, ids=lambda c: c.name)
def test_reward_broadcasts_tasks_against_trajectories(cls):
    """Relabelers call reward with task ids [K, 1, 1] against states [1, M, T, dim]."""
    fam = family(cls)
    rows = rollout(fam, [0, 1], 5)
    s = np.stack([r[0] for r in rows], axis=1)[None]  # [1, M=2, T=5, dim]
    a = np.stack([r[1] for r in rows], axis=1)[None]
    s2 = np.stack([r[2].state for r in rows], axis=1)[None]
    ks = np.array([3, 0, 4])
    r = fam.reward(ks[:, None, None], s, a, s2)
    assert r.shape == (3, 2, 5)
    for i, k in enumerate(ks):
        np.testing.assert_array_equal(r[i], fam.reward(np.full((2, 5), k), s[0], a[0], s2[0]))


@pytest.mark.parametrize("cls", GOAL_FAMILIES, ids=lambda c: c.name)
def test_relabelled_rewards_equal_stepping_with_the_other_goal(cls):
    """Reward of task A's trajectory under task B = stepping A's physics with B's goal."""
    fam = family(cls)
    a_id, b_id = 0, 5
    own = rollout(fam, [a_id], 30)
    twin = copy.copy(fam)
    goals = fam.tasks.goals.copy()
    goals[a_id] = goals[b_id]
    twin.tasks = TaskSet(goals=goals, params=fam.tasks.params)
    twin_rows = rollout(twin, [a_id], 30)
    for (s, act, out), (_, _, twin_out) in zip(own, twin_rows, strict=True):
        np.testing.assert_array_equal(twin_out.state, out.state)  # same physics
        b = np.array([b_id])
        np.testing.assert_array_equal(fam.reward(b, s, act, out.state), twin_out.reward)
        np.testing.assert_array_equal(
            fam.reward(b, s, act, out.state, dense=True), twin_out.dense_reward
        )
    dense_own = np.concatenate([out.dense_reward for _, _, out in own])
    dense_twin = np.concatenate([out.dense_reward for _, _, out in twin_rows])
    assert not np.allclose(dense_own, dense_twin)


@pytest.mark.parametrize("cls", GOAL_FAMILIES, ids=lambda c: c.name)
def test_hindsight_goals_from_reached_states(cls):
    """HTR's hooks: rewards for any goals, and the goal a reached state achieves."""
    fam = family(cls)
    rows = rollout(fam, [0, 1], 12)
    s = np.stack([r[0] for r in rows], axis=1)  # [M=2, T, dim]
    a = np.stack([r[1] for r in rows], axis=1)
    s2 = np.stack([r[2].state for r in rows], axis=1)
    ids = np.array([[0], [1]])
    for dense in (False, True):
        np.testing.assert_array_equal(
            fam.reward_for_goals(fam.goal_of(ids), s, a, s2, dense),
            fam.reward(ids, s, a, s2, dense),
        )
    final_goal = fam.goal_from_state(s2[:, -1])  # [M, 2]
    np.testing.assert_array_equal(final_goal, s2[:, -1, :2])
    hindsight = fam.reward_for_goals(final_goal[:, None, :], s, a, s2)
    far = fam.reward_for_goals(s2[:, -1:, :2] + 100.0, s, a, s2)
    if fam.sparse:  # the full goal bonus at the reached state, none far away
        np.testing.assert_allclose(hindsight[:, -1] - far[:, -1], 1.0)
    else:
        np.testing.assert_array_equal(hindsight[:, -1], 0.0)


@pytest.mark.parametrize("cls", [HopperParams, WalkerParams, *DMC_FAMILIES], ids=lambda c: c.name)
def test_shared_reward_families_relabel_to_the_same_reward(cls):
    fam = family(cls)
    assert fam.shared_reward
    for s, act, out in rollout(fam, [0], 20):
        np.testing.assert_array_equal(fam.reward(np.array([7]), s, act, out.state), out.reward)


@pytest.mark.parametrize("cls", DMC_FAMILIES, ids=lambda c: c.name)
def test_dmc_reward_is_the_suite_task_reward(cls):
    fam = family(cls)
    env = DmControlBackend().make(fam, 3)
    env.set_tasks(np.array([0, 1, 2]))
    env.reset(np.random.default_rng(3))
    rng = np.random.default_rng(4)
    rewards = []
    for _ in range(30):
        out = env.step(rng.uniform(-1, 1, size=(3, fam.action_dim)))
        suite = [t.get_reward(p) for t, p in zip(env.suite_tasks, env.physics, strict=True)]
        np.testing.assert_allclose(out.reward, suite, rtol=0, atol=1e-12)
        obs = [
            np.concatenate([np.ravel(v) for v in t.get_observation(p).values()])
            for t, p in zip(env.suite_tasks, env.physics, strict=True)
        ]
        np.testing.assert_array_equal(out.obs, np.stack(obs))
        rewards.append(out.reward)
    assert np.all((np.array(rewards) >= 0) & (np.array(rewards) <= 1))


def test_hopper_reward_terms():
    fam = family(HopperParams)
    s = np.zeros((1, fam.state_dim))
    s[0, 1] = 1.25
    s2 = s.copy()
    s2[0, 0] = 0.016  # moved 1.6 cm in one 0.008 s step: 2 m/s
    a = np.full((1, 3), 0.5)
    np.testing.assert_allclose(fam.reward([0], s, a, s2), [2.0 + 1.0 - 1e-3 * 0.75])
    fallen = s2.copy()
    fallen[0, 1] = 0.5
    assert fam.terminated(fallen)[0] and not fam.terminated(s2)[0]
    np.testing.assert_allclose(fam.reward([0], s, a, fallen), [2.0 - 1e-3 * 0.75])


def test_terminations():
    ant, hum, walker = (
        family(AntGoalParamsSparse),
        family(HumanoidGoalParamsSparse),
        family(WalkerParams),
    )
    upside = np.zeros((4, ant.state_dim))
    assert not ant.terminated(upside).any()
    assert not family(PointRobotParams).terminated(np.full((3, 6), 50.0)).any()
    s = np.zeros((2, hum.state_dim))
    s[:, 2] = [1.4, 0.8]
    np.testing.assert_array_equal(hum.terminated(s), [False, True])
    w = np.zeros((3, walker.state_dim))
    w[:, 1] = [1.25, 0.7, 1.25]
    w[2, 2] = 1.2
    np.testing.assert_array_equal(walker.terminated(w), [False, True, True])


@pytest.mark.parametrize("cls", [HopperParams, WalkerParams])
def test_healthy_is_gymnasiums_test_on_nan_inf_and_boundary_states(cls):
    """`healthy` compares each state column once with its tightest bounds: the same
    answer as Gymnasium's literal test (z, angle, then state_vector()[2:] where bounded)."""
    fam = family(cls)

    def literal(state):
        z, angle = state[..., 1], state[..., 2]
        ok = (fam.healthy_z[0] < z) & (z < fam.healthy_z[1])
        ok &= (fam.healthy_angle[0] < angle) & (angle < fam.healthy_angle[1])
        lo, hi = fam.healthy_state
        if np.isfinite(lo) or np.isfinite(hi):
            ok &= np.all((lo < state[..., 2:]) & (state[..., 2:] < hi), axis=-1)
        return ok

    rng = np.random.default_rng(0)
    s = rng.normal(size=(40000, fam.state_dim)) * 0.6
    s[:, 1] += 1.0
    bounds = {b for pair in (fam.healthy_z, fam.healthy_angle, fam.healthy_state) for b in pair}
    for value in [np.nan, np.inf, -np.inf, *bounds]:  # every bound itself: strict tests
        s[rng.random(s.shape) < 0.004] = value
    expected = literal(s)
    assert 0.05 < expected.mean() < 0.95  # both answers occur
    np.testing.assert_array_equal(fam.healthy(s), expected)
    np.testing.assert_array_equal(fam.healthy(s.reshape(200, 200, -1)), expected.reshape(200, 200))


def test_goal_family_rewards():
    ant = family(AntGoalParamsSparse)
    g = ant.tasks.goals[0]
    s = np.zeros((1, ant.state_dim))
    s2 = s.copy()
    s2[0, :2] = g + np.array([0.4, 0.0])
    a = np.zeros((1, 8))
    np.testing.assert_allclose(ant.reward([0], s, a, s2), [0.5 + 0.05])
    np.testing.assert_allclose(ant.reward([0], s, a, s2, dense=True), [-0.4 + 0.05])
    s2[0, :2] = g + np.array([0.6, 0.6])
    np.testing.assert_allclose(ant.reward([0], s, a, s2), [0.05])
    np.testing.assert_allclose(ant.reward([0], s, a, s2, dense=True), [-1.2 + 0.05])
    hum = family(HumanoidGoalParamsSparse)
    hs = np.zeros((1, hum.state_dim))
    hs[0, 2] = 1.4
    hs[0, :2] = hum.tasks.goals[1]
    act = np.ones((1, 17))
    np.testing.assert_allclose(hum.reward([1], hs, act, hs), [1.0 + 5.0 - 0.1 * 17 * 0.16])
    pm = family(PointRobotGoalParamsSparse)
    ps = np.zeros((1, 6))
    ps[0, :2] = pm.tasks.goals[2] * 0.9
    np.testing.assert_allclose(pm.reward([2], ps, np.zeros((1, 2)), ps), [0.5])


def test_point_mass_reaches_goal_at_distance_one_under_nominal_physics():
    """A P-controller on position gets within 0.1 of the goal in 60 % of the horizon."""
    fam = PointRobotParams(PointRobotParams.Config(log_scale_limit=0.0))
    for values in fam.tasks.params.values():
        np.testing.assert_array_equal(values, 1.0)
    goals = np.array([[1.0, 0.0], [0.0, -1.0], [-0.6, 0.8], [-0.7071, -0.7071]])
    env = MujocoBackend().make(fam, len(goals))
    _, state = env.reset(np.random.default_rng(0))
    budget = int(0.6 * fam.max_path_length)
    reached = np.zeros(len(goals), dtype=bool)
    for _ in range(budget):
        action = np.clip(3.0 * (goals - state[:, :2]) - state[:, 3:5], -1, 1)
        state = env.step(action).state
        reached |= np.linalg.norm(state[:, :2] - goals, axis=1) < 0.1
    assert reached.all()


def test_point_mass_needs_more_than_a_few_steps():
    """Guards the tuning from the other side: full thrust covers < 0.5 in 5 of 50 steps."""
    fam = PointRobotParams(PointRobotParams.Config(log_scale_limit=0.0))
    env = MujocoBackend().make(fam, 1)
    _, state = env.reset(np.random.default_rng(0))
    for _ in range(5):
        state = env.step(np.array([[1.0, 0.0]])).state
    assert 0.05 < state[0, 0] < 0.5


@pytest.mark.parametrize("cls", ALL_FAMILIES, ids=lambda c: c.name)
def test_registry_yaml_matches_family_config(cls):
    doc = yaml.safe_load((REGISTRY / f"{cls.name}.yaml").read_text())
    assert set(doc) <= {"env", "bases", "relabelers"} and {"env", "bases"} <= set(doc)
    fields = {f.name: f.default for f in dataclasses.fields(cls.Config)}
    assert doc["env"] == fields
    assert set(doc["bases"]["pearl"]) <= PEARL_KEYS
    if cls.sparse:  # AIR transfers no zero-return candidate on a sparse family
        assert doc["relabelers"] == {"air": {"min_return": 0.0}}


@pytest.mark.parametrize("name", ["point-robot", "sparse-point-robot"])
def test_registry_yaml_for_point_robots(name):
    cls = {ep.name: ep for ep in entry_points(group="drat.envs")}[name].load()
    doc = yaml.safe_load((REGISTRY / f"{name}.yaml").read_text())
    assert doc["env"] == {f.name: f.default for f in dataclasses.fields(cls.Config)}
    assert set(doc["bases"]["pearl"]) <= PEARL_KEYS
    assert doc["bases"]["pearl"]["reward_scale"] == 100.0


def test_entry_points_resolve_to_these_classes():
    found = {ep.name: ep for ep in entry_points(group="drat.envs")}
    for cls in ALL_FAMILIES:
        assert found[cls.name].load() is cls
