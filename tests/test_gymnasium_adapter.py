"""`make_gymnasium_env`: every family passes Gymnasium's env checker on its backends."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import drat_cli.envs
from drat_cli.envs.gymnasium_adapter import make_gymnasium_env
from drat_cli.envs.locomotion import HopperParams

PAIRS = [
    ("point-robot", "analytic"),
    ("sparse-point-robot", "analytic"),
    ("point-robot-params", "mujoco"),
    ("point-robot-params", "dm-control"),
    ("point-robot-goal-params-sparse", "mujoco"),
    ("point-robot-goal-params-sparse", "dm-control"),
    ("hopper-params", "mujoco"),
    ("hopper-params", "dm-control"),
    ("walker-params", "mujoco"),
    ("walker-params", "dm-control"),
    ("ant-goal-params-sparse", "mujoco"),
    ("ant-goal-params-sparse", "dm-control"),
    ("humanoid-goal-params-sparse", "mujoco"),
    ("humanoid-goal-params-sparse", "dm-control"),
    ("dmc-walker-walk-params", "dm-control"),
    ("dmc-cheetah-run-params", "dm-control"),
]


@pytest.mark.parametrize(("name", "backend"), PAIRS)
def test_check_env(name, backend):
    env = make_gymnasium_env(name, task=1, split="test", backend=backend)
    with warnings.catch_warnings():
        # unbounded observation boxes, as in Gymnasium's own MuJoCo envs
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env, skip_render_check=True)
    assert env.unwrapped.task_id == env.unwrapped.family.test_ids[1]


def test_lazy_reexport_from_envs_package():
    assert drat_cli.envs.make_gymnasium_env is make_gymnasium_env
    with pytest.raises(AttributeError):
        _ = drat_cli.envs.no_such_thing


def test_episode_truncates_at_the_horizon_and_reports_dense_reward():
    env = make_gymnasium_env("point-robot-goal-params-sparse", task=0)
    obs, info = env.reset(seed=3)
    assert obs.shape == (6,) and info["state"].shape == (6,)
    steps, truncated = 0, False
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert not terminated
        assert reward >= 0.0 and info["dense_reward"] <= 0.0
    assert steps == env.unwrapped.family.max_path_length


def test_accepts_a_family_instance_and_defaults_to_its_first_backend():
    fam = HopperParams()
    env = make_gymnasium_env(fam, task=2)
    assert env.unwrapped.family is fam and env.unwrapped.backend == "mujoco"
    assert env.unwrapped.task_id == fam.train_ids[2]
    assert make_gymnasium_env("dmc-cheetah-run-params").unwrapped.backend == "dm-control"
    assert isinstance(env, gymnasium.Env)


def test_same_seed_same_episode():
    env = make_gymnasium_env("walker-params", task=0)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        rewards = [env.step(np.full(6, 0.3))[1] for _ in range(10)]
        runs.append((obs, rewards))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown env 'nope'"):
        make_gymnasium_env("nope")
    with pytest.raises(ValueError, match="out of range"):
        make_gymnasium_env("hopper-params", task=10, split="test")
    with pytest.raises(ValueError, match="valid splits"):
        make_gymnasium_env("hopper-params", split="val")
    with pytest.raises(ValueError, match="dm-control"):
        make_gymnasium_env("dmc-walker-walk-params", backend="mujoco")
