"""`drat estimate` (docs/estimate.md): the simulator's truth, the targets against it, and
what the command refuses before any rollout."""

from __future__ import annotations

import functools
import json
import math
import sys
import textwrap

import numpy as np
import pytest

from drat_cli import discovery
from drat_cli.components import construct
from drat_cli.compose import compose
from drat_cli.config import ConfigError
from drat_cli.estimate import EstimateSettings, plan, run_estimate
from drat_cli.reference_policies import (
    REFERENCE_CONTROLLERS,
    GaussianPolicy,
    straight_line_controller,
)
from drat_cli.truth import (
    RolloutSpec,
    SettableSim,
    mc_values,
    mc_values_parallel,
    rollout_pool,
)


def family_of(env: str, *overrides: str):
    cfg = compose(env, "pearl", "none", "td", preset="cpu", overrides=list(overrides))
    return construct("envs", env, cfg.env)


# -- the truth ------------------------------------------------------------------------------
@pytest.mark.parametrize("env", ["point-robot-params", "hopper-params"])
def test_a_set_state_continues_a_logged_trajectory_bit_for_bit(env):
    """Set a fresh simulator (other slot count, other tasks before) to a state saved in the
    middle of a logged trajectory and replay the logged actions: the same states, exactly."""
    family = family_of(env, "env.log_scale_limit=2")
    ids = np.asarray(family.train_ids)[:3]
    sim = SettableSim(family, 3)
    sim.set_tasks(ids)
    rng = np.random.default_rng(1)
    sim.reset(rng)
    T = 30
    full, states, actions = [sim.get_state()], [sim.state()], []
    for _ in range(T):
        a = rng.uniform(-1.0, 1.0, size=(3, family.action_dim))
        out = sim.step(a)
        actions.append(a)
        states.append(out.state)
        full.append(sim.get_state())
    t0 = 11
    other = SettableSim(family, 5)
    other.set_tasks(np.asarray(family.train_ids)[5:10])  # other physics first
    other.reset(np.random.default_rng(2))
    slots = np.array([4, 0, 2])
    tasks = other.task_ids.copy()
    tasks[slots] = ids
    other.set_tasks(tasks)
    other.set_state(full[t0], slots)
    for t in range(t0, T):
        a = np.zeros((5, family.action_dim))
        a[slots] = actions[t]
        out = other.step(a)
        assert np.array_equal(out.state[slots], states[t + 1])  # exact, not close
    assert not np.array_equal(states[t0 + 1], states[t0])  # the trajectory moves


def test_the_straight_line_controller_s_values_match_their_closed_form():
    """Analytic point robot, r = −‖s' − g‖, a = 3 (g − s) unclipped: the distance shrinks
    by 0.7 a step, V(s) = −c · 0.7 D (1 − (0.7γ)^L) / (1 − 0.7γ); deterministic → K = 1."""
    family = family_of("point-robot")
    goals = np.asarray(family.tasks.goals)
    pi = GaussianPolicy(straight_line_controller, goals, 2, 0.0)
    rng = np.random.default_rng(0)
    ids = np.asarray(family.train_ids)[:6]
    offset = rng.uniform(-0.3, 0.3, size=(6, 2))  # |3 (g − s)| ≤ 0.9: never clipped
    states = goals[ids] - offset
    gamma, scale, L = 0.96, 100.0, 113
    spec = RolloutSpec(gamma, scale, False, L, batch=4)
    res = mc_values(SettableSim(family, 4), pi, ids, states, 1, spec, rng)
    D = np.linalg.norm(offset, axis=-1)
    c = 0.7 * gamma
    closed = -scale * 0.7 * D * (1.0 - c**L) / (1.0 - c)
    np.testing.assert_allclose(res.mean, closed, rtol=1e-12)
    assert res.k == 1 and np.all(res.std == 0.0)
    # the same values from two worker processes, each on its share of the states
    pool = rollout_pool(2)
    assert pool is not None
    pool.key, pool.build_family, pool.n_slots = "pr", functools.partial(family_of, "point-robot"), 4
    try:
        par = mc_values_parallel(SettableSim(family, 4), pi, ids, states, 1, spec, rng, None, pool)
    finally:
        pool.close()
    np.testing.assert_allclose(par.mean, closed, rtol=1e-12)
    assert par.rollouts == 6


def test_the_reference_controllers_cover_the_families_the_estimate_runs_on():
    assert set(REFERENCE_CONTROLLERS) == {
        "point-robot",
        "sparse-point-robot",
        "point-robot-params",
        "point-robot-goal-params-sparse",
        "hopper-params",
        "walker-params",
    }


def small(tmp_path, **kw) -> EstimateSettings:
    base = dict(
        env="point-robot-goal-params-sparse",
        targets=["td"],
        out=tmp_path / "est",
        pairs=4,
        trajectories=2,
        etas=[0.0],
        mismatch=[0.0, 3.0],
        pi_std=0.0,  # deterministic π: K = 1 (td reads no log-probability)
    )
    base.update(kw)
    return EstimateSettings(**base)  # type: ignore[arg-type]


def test_td_with_an_exact_critic_is_exact_without_mismatch_and_biased_with_it(tmp_path):
    """td's r_j + γ V_j(s') is Q_j^π when task i's s' is task j's (mismatch 0) and not when
    the dynamics differ (s' from task i's dynamics)."""
    result = run_estimate(plan(small(tmp_path)), lambda *a: None)
    by_level = {lv["mismatch"]: lv for lv in result["levels"]}
    exact, mismatched = by_level[0.0], by_level[3.0]
    spread0 = exact["truth"]["spread_q"]
    row0 = exact["results"][0]
    assert exact["truth"]["k"] == 1 and spread0 > 1.0
    assert abs(row0["bias"]) < 1e-5 * spread0 and row0["rmse"] < 1e-5 * spread0  # float32
    row3 = mismatched["results"][0]
    assert row3["rel_rmse"] > 0.01  # at least 1000 times the rounding of mismatch 0


# -- refusals, before any rollout -----------------------------------------------------------
@pytest.fixture
def no_rollouts(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a rollout ran before the refusal")

    monkeypatch.setattr("drat_cli.truth.SettableSim.__init__", refuse)


def test_a_family_whose_state_cannot_be_set_is_refused(tmp_path, no_rollouts):
    with pytest.raises(ConfigError) as exc:
        plan(small(tmp_path, env="dmc-walker-walk-params"))
    msg = str(exc.value)
    assert "'dmc-walker-walk-params' has no simulator whose state drat can set" in msg
    assert "dm-control" in msg and "hopper-params" in msg and "point-robot-params" in msg


def test_a_checkpoint_of_another_family_is_refused(tmp_path, no_rollouts):
    import torch

    from drat_cli.checkpoint import FORMAT, FORMAT_VERSION
    from drat_cli.config import to_yaml

    cfg = compose("hopper-params", "pearl", "none", "td", preset="cpu")
    path = tmp_path / "latest.pt"
    torch.save(
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "config": to_yaml(cfg),
            "iteration": 3,
            "base": {},
        },
        path,
    )
    with pytest.raises(ConfigError) as exc:
        plan(small(tmp_path, checkpoint=path))
    msg = str(exc.value)
    assert "is a run on env 'hopper-params', not on --env 'point-robot-goal-params-sparse'" in msg
    assert "Give --env hopper-params" in msg


BROKEN_TARGET = """\
from dataclasses import dataclass

import torch


@dataclass
class Cfg:
    name: str = "no-values"
    horizon: int = 1


class NoValues:
    Config = Cfg
    name = "no-values"
    horizon = 1
    needs_critic = needs_dynamics = updates_rho_l = needs_model_next = False
    metrics = ()
    plots = {}

    def __init__(self, cfg=None):
        self.cfg = cfg

    def dynamics_weights(self, source_task, target_task, obs, act, next_obs, dynamics, rho_l,
                         valid=None):
        return torch.ones(obs.shape[:2]), {}

    def targets(self, windows, gamma, rho_l):
        return windows.reward

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass
"""


@pytest.fixture
def broken_target(tmp_path, monkeypatch):
    """A third-party target registered in `drat.targets` (a dist-info on sys.path) that has
    no `values` and whose `targets` returns a bare tensor."""
    site = tmp_path / "site"
    (site / "drat_broken").mkdir(parents=True)
    (site / "drat_broken" / "__init__.py").write_text(textwrap.dedent(BROKEN_TARGET))
    info = site / "drat_broken-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: drat-broken\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[drat.targets]\nno-values = drat_broken:NoValues\n")
    monkeypatch.syspath_prepend(str(site))
    discovery.clear_cache()
    yield "no-values"
    sys.modules.pop("drat_broken", None)
    monkeypatch.undo()
    discovery.clear_cache()


def test_a_target_plugin_that_misses_the_protocol_is_refused(tmp_path, broken_target, no_rollouts):
    with pytest.raises(ConfigError) as exc:
        plan(small(tmp_path, targets=["td", broken_target]))
    msg = " ".join(str(exc.value).split())
    assert msg.startswith(
        "these value targets do not meet drat's ValueTarget protocol (drat_cli.api), so no "
        "rollout was run: target 'no-values' (drat-broken):"
    )
    assert "`values`" in msg and "`drat check no-values td`" in msg


def test_bad_values_are_refused_with_the_valid_ones(tmp_path, no_rollouts):
    with pytest.raises(ConfigError, match="--pairs must be at least 1"):
        plan(small(tmp_path, pairs=0))
    with pytest.raises(ConfigError, match="--mu-std must be > 0"):
        plan(small(tmp_path, mu_std=0.0))
    with pytest.raises(ConfigError, match="is not KEY=VALUE"):
        plan(small(tmp_path, targets=["drae,between-task"]))
    with pytest.raises(ConfigError, match="target.kernel=.nope. must be one of paper"):
        plan(small(tmp_path, targets=["drae,kernel=nope"]))


# -- the command ----------------------------------------------------------------------------
def test_drat_estimate_writes_its_table_json_and_figure(cli, tmp_path):
    """The analytic sparse point robot (fast rollouts), a stochastic π (K from the pilot)."""
    out = tmp_path / "est"
    res = cli(
        "estimate",
        "--env",
        "sparse-point-robot",
        "--target",
        "td",
        "--target",
        "drae,kernel=one",
        "--pairs",
        "4",
        "--trajectories",
        "2",
        "--eta",
        "0,0.3",
        "--out",
        out,
    )
    assert "drat estimate" in res.output and "RMSE" in res.output
    assert "mismatch none: collecting" in res.output  # a plain line per step off a terminal
    data = json.loads((out / "estimate.json").read_text())
    assert data["targets"] == ["td", "drae,kernel=one"]
    assert data["mismatch"] == [None]  # the family has no dynamics parameters
    rows = [r for lv in data["levels"] for r in lv["results"]]
    assert len(rows) == 2 * 2
    for r in rows:
        assert math.isfinite(r["bias"]) and r["rmse"] >= abs(r["bias"]) - 1e-9
        assert r["bias_ci"][0] <= r["bias"] <= r["bias_ci"][1]
        assert r["rows"] == 4 * 20 and r["pairs"] == 4
    t = data["levels"][0]["truth"]
    assert t["k"] > 1 and not t["deterministic_policy"]  # π is stochastic here
    assert t["q_se_rms_over_spread"] <= 0.02
    md = (out / "estimate.md").read_text()
    assert "| mismatch | η | target |" in md and "drae,kernel=one" in md
    assert (out / "estimate.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_drat_estimate_judges_targets_with_a_checkpoint_s_policy_and_critic(cli, tmp_path):
    run = tmp_path / "run"
    env = "point-robot-goal-params-sparse"
    cli("train", "--env", env, "--method", "drat", "--preset", "smoke", "--quiet", "--run-dir", run)
    out = tmp_path / "est"
    args = ["estimate", "--env", env, "--target", "td", "--target", "drae-mb", "--pairs", "2"]
    args += ["--trajectories", "1", "--k-max", "8", "--out", out]
    cli(*args, "--checkpoint", run / "checkpoints" / "latest.pt")
    data = json.loads((out / "estimate.json").read_text())
    assert data["etas"] == [None] and data["checkpoint"].endswith("latest.pt")
    rows = data["levels"][0]["results"]
    assert [r["eta"] for r in rows] == [None, None] and all(math.isfinite(r["rmse"]) for r in rows)
    snapshot = run / "checkpoints" / "iter_000000.pt"  # weights only: no encoder buffers
    res = cli(*args, "--checkpoint", snapshot, expect=2)
    assert "needs the run's buffers" in " ".join(res.output.split())


def test_the_oracle_model_makes_the_model_based_target_nearly_exact(tmp_path):
    """With the simulator as p_ψ, an exact critic and ρπ = 0 (deterministic π), drae-mb's
    r_j + γ V_j(ŝ'_j) is off only by r_j's next state; td bootstraps at task i's s'."""
    s = small(tmp_path, env="point-robot-params", targets=["td", "drae-mb"], mismatch=[3.0])
    s.oracle_model = True
    result = run_estimate(plan(s), lambda *a: None)
    td, mb = result["levels"][0]["results"]
    assert result["model"] == "oracle" and td["target"] == "td"
    assert mb["rmse"] < 0.2 * td["rmse"] and td["rel_rmse"] > 0.005


def test_a_run_with_diagnose_every_logs_the_true_value_check(cli, tmp_path):
    """`run.diagnose_every=1`: every iteration logs V̂ and the target against Monte-Carlo
    rollouts from transferred starts; without it (the default 0) nothing is logged."""
    import csv

    env = ("--env", "point-robot-goal-params-sparse", "--method", "drat", "--preset", "smoke")
    keys = ("diag/true_value", "diag/true_value_se", "diag/true_bias_v", "diag/true_bias_target")
    cli("train", *env, "--quiet", "--run-dir", tmp_path / "on", "run.diagnose_every=1")
    rows = list(csv.DictReader((tmp_path / "on" / "progress.csv").open()))
    assert len(rows) == 2
    for row in rows:
        assert all(math.isfinite(float(row[k])) for k in keys)
        assert float(row["diag/true_value_se"]) >= 0.0
    cli("train", *env, "--quiet", "--run-dir", tmp_path / "off")
    header = (tmp_path / "off" / "progress.csv").read_text().splitlines()[0].split(",")
    assert not any(k in header for k in keys)


def test_rollout_workers_run_mujoco_with_idle_slots():
    """Each worker builds its own simulator; fewer rollouts than slots leaves slots idle."""
    family = family_of("point-robot-params", "env.log_scale_limit=1")
    sim = SettableSim(family, 64)
    ids = np.asarray(family.train_ids)[np.arange(64) % len(family.train_ids)]
    sim.set_tasks(ids)
    sim.reset(np.random.default_rng(0))
    full = sim.get_state()
    pi = GaussianPolicy(REFERENCE_CONTROLLERS["point-robot-params"][1], family.tasks.goals, 2, 0.1)
    spec = RolloutSpec(0.9, 10.0, False, 20, 64)
    pool = rollout_pool(2)
    assert pool is not None
    build = functools.partial(family_of, "point-robot-params", "env.log_scale_limit=1")
    pool.key, pool.build_family, pool.n_slots = "prp", build, 64
    try:
        r = mc_values_parallel(
            sim, pi, ids[:10], full[:10], 3, spec, np.random.default_rng(1), None, pool
        )
    finally:
        pool.close()
    assert r.rollouts == 30 and np.all(np.isfinite(r.mean)) and np.all(r.std > 0)


def test_a_target_that_raises_while_judged_is_one_paragraph_naming_it(cli, tmp_path, monkeypatch):
    from drat_cli.targets.drae import DRAETarget

    def broken(self, *args, **kwargs):
        raise ValueError("needs something this run does not have")

    monkeypatch.setattr(DRAETarget, "dynamics_weights", broken)
    args = ["estimate", "--env", "sparse-point-robot", "--target", "td", "--target", "drae"]
    small = ["--pairs", "2", "--trajectories", "2", "--eta", "0", "--pi-std", "0"]
    res = cli(*args, *small, "--out", tmp_path, expect=2)
    text = " ".join(res.output.split())
    assert "Traceback" not in res.output
    assert "target 'drae' (drat-cli 0.1.0) failed while drat estimate judged 'drae'" in text
    assert "ValueError: needs something this run does not have" in text


def test_the_fitted_model_carries_what_every_kernel_reads(cli, tmp_path):
    """bandwidth model_rmse reads p_ψ's held-out RMSE, kernel classifier the classifiers:
    drat estimate fits both, as the transfer component does in training."""
    res = cli(
        "estimate", "--env", "point-robot-goal-params-sparse", "--mismatch", "1", "--eta", "0",
        "--target", "drae,kernel=between-task,bandwidth=model_rmse",
        "--target", "drae,kernel=classifier", "--pairs", "2", "--trajectories", "2",
        "--pi-std", "0", "--out", tmp_path,
    )  # fmt: skip
    data = json.loads((tmp_path / "estimate.json").read_text())
    rows = [r for lv in data["levels"] for r in lv["results"]]
    assert len(rows) == 2 and all(math.isfinite(r["rmse"]) for r in rows), res.output


def test_config_overrides_reach_the_fitted_model_and_bad_keys_are_refused(tmp_path):
    """`--set KEY=VALUE` (EstimateSettings.overrides) changes the composed run config the
    dynamics model is fitted from; an unknown key is refused before any rollout."""
    from drat_cli.estimate import TargetSpec, compose_level

    s = small(tmp_path, overrides=["transfer.dynamics_train_steps=7"])
    cfg = compose_level(s, 3.0, TargetSpec("td"))
    assert cfg.transfer.dynamics_train_steps == 7
    assert compose_level(small(tmp_path), 3.0, TargetSpec("td")).transfer.dynamics_train_steps != 7
    with pytest.raises(ConfigError, match="transfer.dynamics_train_stepz"):
        plan(small(tmp_path, overrides=["transfer.dynamics_train_stepz=7"]))
