"""The `mjx` backend: the `mujoco` backend's trajectories, task swaps, Gymnasium, a PEARL run.

Each (model, slot count, precision) compiles once per process, which takes 15-60 s on a
busy 2-core machine (hopper and walker are the slow ones, so their tests are `slow`);
JAX's persistent cache (~/.cache/drat/jax) makes later runs faster. PEARL's smoke runs
on every family with mjx are in tests/test_every_family.py (point-robot-params fast,
hopper-params and the others slow).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import warnings

import numpy as np
import pytest

from drat_cli import discovery
from drat_cli.backends.mujoco import MujocoBackend

HAVE_MJX = all(importlib.util.find_spec(m) is not None for m in ("jax", "mujoco.mjx"))
needs_mjx = pytest.mark.skipif(
    not HAVE_MJX, reason="the [jax] extra (jax, mujoco-mjx) is not installed"
)
# one worker under pytest-xdist, so that tests of one model share its compiled programs
pytestmark = pytest.mark.xdist_group("mjx")
TASKS = np.array([0, 1, 2])  # three train tasks, each with its own multipliers
STEPS = 20
TOLERANCE = {"float64": 1e-9, "float32": 1e-4}
# float32 rounding can tip a contact's onset to the other side of a step, after which the
# two trajectories part (seen for 1 of 4 seeds on the point robot and on walker); the
# actions below (seed 10, reset seed 0) meet no such fork on the three families
ACTION_SEED, RESET_SEED = 10, 0
FAST = ["point-robot-params"]
SLOW = ["hopper-params", "walker-params"]
_FAMILIES: dict[str, object] = {}


def family(name: str):
    if name not in _FAMILIES:
        _FAMILIES[name] = discovery.load("envs", name)()
    return _FAMILIES[name]


def mjx_env(fam, n: int, precision: str = "float64"):
    from drat_cli.backends.mjx import MjxBackend, MjxConfig

    return MjxBackend(MjxConfig(precision=precision)).make(fam, n)


def assert_close(a, b, tol: float) -> None:
    # |a - b| <= tol + tol·|b|: absolute near zero, relative for large velocities (float32)
    np.testing.assert_allclose(a, b, rtol=tol if tol > 1e-9 else 0.0, atol=tol)


def run_both(fam, envs, actions, rng_seed: int, check, slots=None) -> None:
    """Reset both envs from the same generator state, then step both with `actions`."""
    outs = [env.reset(np.random.default_rng(rng_seed), slots) for env in envs]
    check(outs[0][0], outs[1][0])
    for a in actions:
        x, y = (env.step(a) for env in envs)
        for field in ("obs", "state", "reward", "dense_reward"):
            check(getattr(x, field), getattr(y, field))
        np.testing.assert_array_equal(x.terminated, y.terminated)


def trajectories_match(name: str, precision: str) -> None:
    fam = family(name)
    mass = fam.tasks.params["body_mass"][TASKS]
    assert len({tuple(m) for m in mass}) == len(TASKS)  # the three tasks differ
    envs = [mjx_env(fam, len(TASKS), precision), MujocoBackend().make(fam, len(TASKS))]
    for env in envs:
        env.set_tasks(TASKS)
    shape = (STEPS, len(TASKS), fam.action_dim)
    actions = np.random.default_rng(ACTION_SEED).uniform(-1, 1, size=shape)
    tol = TOLERANCE[precision]
    run_both(fam, envs, actions, RESET_SEED, lambda a, b: assert_close(a, b, tol))


def compare(name: str, precision: str) -> None:
    """float64 here; float32 in a process of its own (a process runs one precision)."""
    if precision == "float64":
        trajectories_match(name, precision)
        return
    done = subprocess.run(
        [sys.executable, __file__, name, precision], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stdout + done.stderr


@needs_mjx
@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("name", FAST)
def test_same_observations_and_rewards_as_mujoco(name, precision):
    compare(name, precision)


@needs_mjx
@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("name", SLOW)
def test_same_observations_and_rewards_as_mujoco_on_locomotion(name, precision):
    compare(name, precision)


@needs_mjx
def test_a_process_runs_one_precision():
    fam = family("point-robot-params")
    mjx_env(fam, 1, "float64")
    with pytest.raises(ValueError, match="one precision per process"):
        mjx_env(fam, 1, "float32")


@needs_mjx
def test_set_tasks_keeps_each_slot_on_its_task_without_recompiling():
    fam = family("point-robot-params")
    env, ref = mjx_env(fam, 3), MujocoBackend().make(fam, 3)
    actions = np.random.default_rng(2).uniform(-1, 1, size=(5, 3, fam.action_dim))
    check = lambda a, b: assert_close(a, b, 1e-9)  # noqa: E731
    for e in (env, ref):
        e.set_tasks(TASKS)
    run_both(fam, (env, ref), actions, 3, check)
    compiled = env._step_fn._cache_size()
    for tasks, slots in (([2, 0, 1], None), ([2, 5, 1], [1]), ([7, 5, 7], [0, 2])):
        for e in (env, ref):
            e.set_tasks(np.array(tasks))
        for slot, task in enumerate(tasks):  # each slot's stacked fields are its task's
            for name in env.field_names:
                np.testing.assert_array_equal(env._rows[name][slot], env._per_task[name][task])
        run_both(fam, (env, ref), actions, 4, check, slots)  # only the changed slots reset
    assert env._step_fn._cache_size() == compiled  # swaps never recompiled the step


@needs_mjx
def test_check_env_through_make_gymnasium_env():
    from gymnasium.utils.env_checker import check_env

    from drat_cli.envs.gymnasium_adapter import make_gymnasium_env

    env = make_gymnasium_env("point-robot-params", task=1, split="test", backend="mjx")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env, skip_render_check=True)
    assert env.unwrapped.backend == "mjx"


@needs_mjx
def test_humanoid_does_not_offer_mjx():
    # MJX has no PGS solver (humanoid.xml's) and no observation extras
    fam = discovery.load("envs", "humanoid-goal-params-sparse")
    assert "mjx" not in fam.backends
    assert "mjx" in discovery.load("envs", "hopper-params").backends


def test_without_the_extra_mjx_is_exit_2_naming_it(cli, tmp_path, monkeypatch):
    for name in [m for m in sys.modules if m == "jax" or m.startswith(("jax.", "mujoco.mjx"))]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "jax", None)  # `import jax` raises ImportError
    monkeypatch.setitem(sys.modules, "mujoco.mjx", None)
    out = cli(
        "train", "--env", "point-robot-params", "--backend", "mjx", "--preset", "smoke",
        "--quiet", "--run-dir", tmp_path / "r", expect=2,
    ).output  # fmt: skip
    flat = " ".join(out.split())
    assert "drat-cli[jax]" in flat and "mujoco-mjx" in flat
    assert "Traceback" not in out and "\n\n" not in out.strip()  # one paragraph
    assert not (tmp_path / "r").exists()


def test_importing_the_backend_does_not_import_jax():
    code = (
        "import sys, drat_cli.backends.mjx\n"
        "bad = [m for m in ('jax', 'mujoco.mjx') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


if __name__ == "__main__":  # `python tests/test_mjx.py FAMILY PRECISION`: one comparison
    trajectories_match(sys.argv[1], sys.argv[2])
