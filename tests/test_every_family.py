"""Every registered family trains with PEARL on every backend it supports, and every method
runs on a sparse-goal family and a shared-reward family (the rest of the grid is `slow`)."""

from __future__ import annotations

import csv
import importlib.util
import math

import pytest

from drat_cli import discovery
from drat_cli.config import registry_names
from drat_cli.methods import method_base

FAMILIES = [n for n in discovery.names("envs")]
HAVE_MJX = all(importlib.util.find_spec(m) is not None for m in ("jax", "mujoco.mjx"))
# mjx compiles each model first (15-60 s here): one family in the fast tests, the rest slow
MJX_FAST = ("point-robot-params",)


def pair(family: str, backend: str):
    if backend != "mjx":
        return (family, backend)
    marks = [pytest.mark.skipif(not HAVE_MJX, reason="the [jax] extra is not installed")]
    # in tests/test_mjx.py's pytest-xdist worker, where jax and the model's programs are loaded
    marks.append(pytest.mark.xdist_group("mjx"))
    if family not in MJX_FAST:
        marks.append(pytest.mark.slow)
    return pytest.param(family, backend, marks=marks)


PAIRS = [pair(f, b) for f in FAMILIES for b in discovery.load("envs", f).backends]
METHODS = registry_names("methods")
# the smoke preset made smaller where these tests look only at whether a family (or method)
# runs: fewer tasks and gradient steps, one evaluation at the end; every phase of
# collection, training and evaluation still runs, and every diagnostic is still written
FEWER_TASKS = ("env.n_train_tasks=2", "env.n_test_tasks=1", "base.meta_batch=2")
SMALLER = ("base.num_tasks_sample=1", "base.num_train_steps_per_itr=1", "run.eval_every=2")
ONE_TEST_TASK = ("env.n_test_tasks=1", "base.num_train_steps_per_itr=1", "run.eval_every=3")


def last_row(run_dir) -> dict[str, str]:
    with (run_dir / "progress.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))[-1]


def assert_finite_diagnostics(row: dict[str, str]) -> None:
    for key, value in row.items():
        if key.startswith(("loss/", "target/", "diag/", "eval/")) and value != "":
            assert math.isfinite(float(value)), (key, value)


@pytest.mark.parametrize("family, backend", PAIRS)
def test_pearl_smoke_on_every_family_and_backend(cli, tmp_path, family, backend):
    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        family,
        "--backend",
        backend,
        "--method",
        "pearl",
        "--preset",
        "smoke",
        "--quiet",
        "--run-dir",
        run,
        *FEWER_TASKS,
        *SMALLER,
    )
    row = last_row(run)
    assert int(row["iteration"]) == 1 and int(row["env_steps"]) > 0
    assert_finite_diagnostics(row)


def methods_on(families):
    return [(f, m) for f in families for m in METHODS]


# the maml and mql bases have no PEARL step counts: one test task, their smoke sizes otherwise
ONE_TEST_TASK_MAML = ("env.n_test_tasks=1", "run.eval_every=3")
OWN_STEP_COUNTS = ("maml", "mql")


def run_method(cli, tmp_path, family, method):
    run = tmp_path / "run"
    args = ("train", "--env", family, "--method", method, "--preset", "smoke", "--quiet")
    if method == "htr" and not hasattr(discovery.load("envs", family), "goal_from_state"):
        out = cli(*args, "--run-dir", run, expect=2).output
        assert "goal" in out  # HTR needs goals; a clear error, not a traceback
        return
    extra = ONE_TEST_TASK_MAML if method_base(method) in OWN_STEP_COUNTS else ONE_TEST_TASK
    cli(*args, "--run-dir", run, "run.iterations=3", *extra)
    assert_finite_diagnostics(last_row(run))


@pytest.mark.parametrize(
    "family, method", methods_on(["point-robot-goal-params-sparse", "hopper-params"])
)
def test_every_method_smoke(cli, tmp_path, family, method):
    run_method(cli, tmp_path, family, method)


@pytest.mark.slow
@pytest.mark.parametrize(
    "family, method",
    methods_on(
        [f for f in FAMILIES if f not in ("point-robot-goal-params-sparse", "hopper-params")]
    ),
)
def test_every_method_smoke_on_the_other_families(cli, tmp_path, family, method):
    run_method(cli, tmp_path, family, method)
