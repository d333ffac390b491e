"""The `mujoco` and `dm-control` backends: parameters per task, identical trajectories, errors."""

from __future__ import annotations

import subprocess
import sys

import mujoco
import numpy as np
import pytest

from drat_cli.api import VecEnv
from drat_cli.backends.analytic import AnalyticBackend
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
from drat_cli.envs.point_robot import PointRobot
from drat_cli.envs.rand_params import PARAM_BASES, nominal_params

MUJOCO_FAMILIES = [
    PointRobotParams,
    PointRobotGoalParamsSparse,
    HopperParams,
    WalkerParams,
    AntGoalParamsSparse,
    HumanoidGoalParamsSparse,
]
BACKENDS = {"mujoco": MujocoBackend, "dm-control": DmControlBackend}
_CACHE: dict[type, object] = {}


def family(cls):
    if cls not in _CACHE:
        _CACHE[cls] = cls()
    return _CACHE[cls]


def slot_model(env, slot):
    """The native MjModel of one slot, whichever backend built the env."""
    return env.models[slot] if hasattr(env, "models") else env.physics[slot].model.ptr


def assert_task_physics(env, fam, slot, task_id):
    model = slot_model(env, slot)
    for name in PARAM_BASES:
        expected = fam.nominal[name] * fam.tasks.params[name][task_id]
        np.testing.assert_array_equal(getattr(model, name), expected)


PAIRS = [(c, b) for c in MUJOCO_FAMILIES for b in BACKENDS] + [
    (DmcWalkerWalkParams, "dm-control"),
    (DmcCheetahRunParams, "dm-control"),
]


@pytest.mark.parametrize(("cls", "backend"), PAIRS, ids=lambda x: getattr(x, "name", x))
def test_set_tasks_writes_nominal_times_multipliers(cls, backend):
    fam = family(cls)
    env = BACKENDS[backend]().make(fam, 2)
    assert isinstance(env, VecEnv)
    pristine = nominal_params(mujoco.MjModel.from_xml_string(fam.model_xml(), fam.model_assets()))
    env.set_tasks(np.array([3, 4]))
    assert_task_physics(env, fam, 0, 3)
    assert_task_physics(env, fam, 1, 4)
    env.set_tasks(np.array([5, 4]))  # A then B on slot 0: B = nominal x B, no trace of A
    assert_task_physics(env, fam, 0, 5)
    assert_task_physics(env, fam, 1, 4)
    for name in PARAM_BASES:  # the family's nominal copies stay nominal
        np.testing.assert_array_equal(fam.nominal[name], pristine[name])
    env.reset(np.random.default_rng(0))
    env.step(np.zeros((2, fam.action_dim)))
    assert_task_physics(env, fam, 0, 5)  # still in place after reset and step


@pytest.mark.parametrize("cls", [PointRobotParams, HopperParams], ids=lambda c: c.name)
def test_derived_constants_follow_the_task(cls):
    """mj_setConst ran: subtree masses match a fresh model given the same parameters."""
    fam = family(cls)
    env = MujocoBackend().make(fam, 1)
    env.set_tasks(np.array([2]))
    env.set_tasks(np.array([6]))
    fresh = mujoco.MjModel.from_xml_string(fam.model_xml())
    for name in PARAM_BASES:
        getattr(fresh, name)[...] = fam.nominal[name] * fam.tasks.params[name][6]
    mujoco.mj_setConst(fresh, mujoco.MjData(fresh))
    np.testing.assert_allclose(env.models[0].body_subtreemass, fresh.body_subtreemass)
    np.testing.assert_allclose(env.models[0].dof_invweight0, fresh.dof_invweight0)
    nominal_subtree = mujoco.MjModel.from_xml_string(fam.model_xml()).body_subtreemass
    assert not np.allclose(env.models[0].body_subtreemass, nominal_subtree)


@pytest.mark.parametrize("cls", MUJOCO_FAMILIES, ids=lambda c: c.name)
def test_task_switch_leaves_no_trace_in_the_dynamics(cls):
    fam = family(cls)
    used = MujocoBackend().make(fam, 1)
    used.set_tasks(np.array([1]))
    used.reset(np.random.default_rng(0))
    used.step(np.ones((1, fam.action_dim)))
    used.set_tasks(np.array([2]))
    fresh = MujocoBackend().make(fam, 1)
    fresh.set_tasks(np.array([2]))
    for env in (used, fresh):
        env.reset(np.random.default_rng(9))
    rng = np.random.default_rng(1)
    for _ in range(10):
        action = rng.uniform(-1, 1, size=(1, fam.action_dim))
        np.testing.assert_array_equal(used.step(action).state, fresh.step(action).state)


@pytest.mark.parametrize("cls", MUJOCO_FAMILIES, ids=lambda c: c.name)
def test_different_tasks_give_different_next_states(cls):
    fam = family(cls)
    env = MujocoBackend().make(fam, 2)
    env.set_tasks(np.array([0, 1]))
    env.reset(np.random.default_rng(5), slots=np.array([0]))
    _, state = env.reset(np.random.default_rng(5), slots=np.array([1]))
    np.testing.assert_array_equal(state[0], state[1])  # same start state
    action = np.tile(np.linspace(-0.8, 0.8, fam.action_dim), (2, 1))
    out = env.step(action)
    for _ in range(3):
        out = env.step(action)
    assert not np.allclose(out.state[0], out.state[1], rtol=0, atol=1e-6)


def _trajectory(env, fam, actions, seed):
    """Rollout with resets of terminated slots; everything a learner would see."""
    env.set_tasks(np.arange(env.n) + 3)
    rng = np.random.default_rng(seed)
    obs, state = env.reset(rng)
    record = {"obs": [obs], "state": [state], "reward": [], "dense": [], "done": []}
    for action in actions:
        out = env.step(action)
        for key, value in (
            ("obs", out.obs),
            ("state", out.state),
            ("reward", out.reward),
            ("dense", out.dense_reward),
            ("done", out.terminated),
        ):
            record[key].append(value)
        if out.terminated.any():
            obs, state = env.reset(rng, slots=np.flatnonzero(out.terminated))
            record["obs"].append(obs)
            record["state"].append(state)
    return {k: np.stack(v) for k, v in record.items()}


@pytest.mark.parametrize("cls", MUJOCO_FAMILIES, ids=lambda c: c.name)
def test_mujoco_and_dm_control_backends_agree(cls):
    fam = family(cls)
    actions = np.random.default_rng(2).uniform(-1, 1, size=(60, 3, fam.action_dim))
    a = _trajectory(MujocoBackend().make(fam, 3), fam, actions, seed=11)
    b = _trajectory(DmControlBackend().make(fam, 3), fam, actions, seed=11)
    assert a["state"].shape == b["state"].shape
    np.testing.assert_allclose(a["state"], b["state"], rtol=0, atol=1e-8)
    np.testing.assert_allclose(a["obs"], b["obs"], rtol=0, atol=1e-8)
    np.testing.assert_allclose(a["reward"], b["reward"], rtol=0, atol=1e-8)
    np.testing.assert_allclose(a["dense"], b["dense"], rtol=0, atol=1e-8)
    np.testing.assert_array_equal(a["done"], b["done"])
    assert np.ptp(a["state"][:, :, 0]) > 1e-3  # something moved


@pytest.mark.parametrize("backend", BACKENDS)
def test_reset_is_deterministic_given_the_generator(backend):
    fam = family(HopperParams)
    env = BACKENDS[backend]().make(fam, 4)
    obs1, s1 = env.reset(np.random.default_rng(42))
    env.step(np.ones((4, 3)))
    obs2, s2 = env.reset(np.random.default_rng(42))
    np.testing.assert_array_equal(obs1, obs2)
    np.testing.assert_array_equal(s1, s2)
    assert np.abs(s1 - np.concatenate([fam.init_qpos, fam.init_qvel])).max() <= 5e-3
    assert not np.allclose(s1[0], s1[1])  # each slot draws its own noise
    _, s3 = env.reset(np.random.default_rng(43), slots=np.array([2]))
    np.testing.assert_array_equal(s3[[0, 1, 3]], s1[[0, 1, 3]])
    assert not np.allclose(s3[2], s1[2])


def test_dmc_reset_is_deterministic_and_seeded():
    fam = family(DmcCheetahRunParams)
    env = DmControlBackend().make(fam, 2)
    a = env.reset(np.random.default_rng(1))[1]
    b = env.reset(np.random.default_rng(1))[1]
    c = env.reset(np.random.default_rng(2))[1]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_actions_are_scaled_to_the_control_range():
    fam = family(HumanoidGoalParamsSparse)
    env = MujocoBackend().make(fam, 1)
    env.reset(np.random.default_rng(0))
    action = np.linspace(-2.0, 2.0, 17)[None]
    env.step(action)
    np.testing.assert_allclose(env.datas[0].ctrl, 0.4 * np.clip(action[0], -1, 1))


def test_step_validates_shapes():
    env = MujocoBackend().make(family(HopperParams), 2)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="task ids"):
        env.set_tasks(np.array([0, 10_000]))


@pytest.mark.parametrize(
    ("backend", "cls", "valid"),
    [
        (MujocoBackend, PointRobot, "analytic"),
        (MujocoBackend, DmcWalkerWalkParams, "dm-control"),
        (DmControlBackend, PointRobot, "analytic"),
    ],
)
def test_wrong_backend_pairing_is_a_clear_error(backend, cls, valid):
    fam = family(cls)
    with pytest.raises(ValueError) as err:
        backend().make(fam, 2)
    message = str(err.value)
    assert fam.name in message and backend.name in message and valid in message
    assert "\n" not in message


def test_analytic_backend_refuses_mujoco_families():
    with pytest.raises(ValueError, match="mujoco, dm-control"):
        AnalyticBackend().make(family(HopperParams), 1)


def test_importing_families_and_backends_does_not_import_simulators():
    code = (
        "import sys\n"
        "import drat_cli.envs, drat_cli.envs.locomotion, drat_cli.envs.point_mass\n"
        "import drat_cli.envs.dmc_suite, drat_cli.backends.mujoco, drat_cli.backends.dm_control\n"
        "bad = [m for m in ('dm_control', 'gymnasium', 'mujoco') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_step_refuses_slots_that_need_a_reset():
    fam = family(PointRobotParams)
    env = MujocoBackend().make(fam, 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 2)))
    env.reset(np.random.default_rng(0))
    env.step(np.zeros((2, 2)))
    env.set_tasks(np.array([0, 7]))  # slot 1 changes task
    with pytest.raises(RuntimeError, match=r"\[1\]"):
        env.step(np.zeros((2, 2)))
    env.reset(np.random.default_rng(0), slots=np.array([1]))
    env.step(np.zeros((2, 2)))


@pytest.mark.parametrize("cls", [HopperParams, DmcWalkerWalkParams], ids=lambda c: c.name)
def test_families_pickle(cls):
    import pickle

    fam = pickle.loads(pickle.dumps(family(cls)))
    np.testing.assert_array_equal(
        fam.tasks.params["body_mass"], family(cls).tasks.params["body_mass"]
    )
    env = BACKENDS[fam.backends[0]]().make(fam, 1)
    env.reset(np.random.default_rng(0))
    env.step(np.zeros((1, fam.action_dim)))
