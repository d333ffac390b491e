"""Late plugin failures caught where they enter: a relabeler's TransferBatch and a value
target's diagnostics are checked before anything is trained on them or written."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from drat_cli import discovery
from drat_cli.relabel.air import AIRRelabel
from drat_cli.targets.drae import DRAETarget
from drat_cli.transfer.batch_check import batch_problems
from drat_cli.transfer.diagnostics import diagnostic_floats

SPARSE = (
    "--env",
    "point-robot-goal-params-sparse",
    "--relabel",
    "air",
    "--preset",
    "smoke",
    "--quiet",
)


def one_paragraph(out: str) -> str:
    assert "Traceback" not in out, out
    return " ".join(out.split())


def broken_select(monkeypatch, how):
    real = AIRRelabel.select

    def select(self, family, store, train_ids, *args, **kwargs):
        batch = real(self, family, store, train_ids, *args, **kwargs)
        return None if batch is None else how(batch, family)

    monkeypatch.setattr(AIRRelabel, "select", select)


def test_per_trajectory_rewards_are_refused_naming_the_relabeler_and_the_field(
    cli, tmp_path, monkeypatch
):
    broken_select(monkeypatch, lambda b, f: dataclasses.replace(b, reward=b.reward.sum(axis=1)))
    run = tmp_path / "run"
    out = cli("train", *SPARSE, "--target", "drae", "--run-dir", run, expect=2).output
    text = one_paragraph(out)
    assert "relabeler 'air' (drat-cli 0.1.0) returned a TransferBatch" in text, text
    assert "reward has shape [" in text and "(one per step)" in text, text
    assert "Nothing was trained on it" in text
    assert not (run / "checkpoints" / "latest.pt").exists()


@pytest.mark.parametrize("target", ["td", "dr"])
def test_a_target_task_outside_the_train_tasks_is_refused(cli, tmp_path, monkeypatch, target):
    def outside(b, family):
        bad = b.target_task.copy()
        bad[0] = family.test_ids[0]  # a test task: transferred data may go to train tasks only
        return dataclasses.replace(b, target_task=bad)

    broken_select(monkeypatch, outside)
    out = cli("train", *SPARSE, "--target", target, "--run-dir", tmp_path / "r", expect=2).output
    text = one_paragraph(out)
    assert "relabeler 'air'" in text and "target_task holds [" in text, text
    assert "which are not train tasks" in text


def test_batch_problems_by_field():
    class Fam:
        obs_dim, action_dim, state_dim = 4, 2, 4
        tasks = list(range(10))

    m, t = 3, 5
    ok = dict(
        obs=np.zeros((m, t, 4), np.float32),
        next_obs=np.zeros((m, t, 4), np.float32),
        action=np.zeros((m, t, 2), np.float32),
        pre_tanh_action=np.zeros((m, t, 2), np.float32),
        state=np.zeros((m, t, 4), np.float32),
        next_state=np.zeros((m, t, 4), np.float32),
        reward=np.zeros((m, t), np.float32),
        dense_reward=np.zeros((m, t), np.float32),
        behaviour_logp=np.zeros((m, t), np.float32),
        terminal=np.zeros((m, t), bool),
        valid=np.ones((m, t), bool),
        source_task=np.array([0, 1, 2]),
        target_task=np.array([1, 2, 3]),
        goal=None,
    )

    def problems(**change):
        return batch_problems(type("B", (), {**ok, **change})(), Fam(), np.arange(8))

    assert problems() == []
    assert problems(action=np.zeros((m, t, 3))) == [
        "action has shape [3, 5, 3], expected [3, 5, 2] (action_dim)"
    ]
    assert problems(valid=np.ones((m, t))) == ["valid has dtype float64, expected bool"]
    nan = ok["reward"].copy()
    nan[1, 2] = np.nan
    assert problems(reward=nan) == [
        "reward holds 1 non-finite value(s) on valid steps (NaN or inf reach the losses)"
    ]
    padded = ok["valid"].copy()
    padded[1, 3:] = False
    nan[1, 2] = 0.0
    nan[1, 4] = np.nan  # garbage on a padded step is ignored
    assert problems(reward=nan, valid=padded) == []
    assert problems(target_task=np.array([1, 9, 3]))[0].startswith("target_task holds [9]")
    assert problems(source_task=np.array([0, 1, 12]))[0].startswith("source_task holds [12]")
    assert problems(target_task=np.array([1.0, 2.0, 3.0])) == [
        "target_task has dtype float64, expected an integer dtype"
    ]
    holes = ok["valid"].copy()
    holes[0, 2] = False
    assert "valid turns True after False" in problems(valid=holes)[0]


def test_diagnostics_become_floats_and_others_are_refused_by_key():
    declared = frozenset({"a", "b", "c", "d"})
    got = diagnostic_floats(
        {"a": torch.tensor(8.0), "b": np.float32(0.5), "c": 3, "d": float("nan")},
        "targets",
        "drae",
        declared,
        set(),
    )
    assert got["a"] == 8.0 and got["b"] == 0.5 and got["c"] == 3.0 and np.isnan(got["d"])
    assert all(type(v) is float for v in got.values())
    for bad in (np.zeros(3), "high", float("inf"), [1.0]):
        with pytest.raises(discovery.PluginError) as err:
            diagnostic_floats({"a": bad}, "targets", "drae", declared, set())
        text = str(err.value)
        assert "target 'drae' (drat-cli 0.1.0)" in text and "'a'" in text, text
    warned: set[str] = set()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            diagnostic_floats({"z": 1.0}, "targets", "drae", declared, warned)
    assert len(caught) == 1 and "'z', which its `metrics` does not declare" in str(
        caught[0].message
    )


def test_a_tensor_diagnostic_reaches_progress_csv_as_a_number(cli, tmp_path, monkeypatch):
    real = DRAETarget.targets

    def targets(self, *args, **kwargs):
        out = real(self, *args, **kwargs)
        diag = {k: torch.tensor(v) for k, v in out.diagnostics.items()}
        return out._replace(diagnostics=diag)

    monkeypatch.setattr(DRAETarget, "targets", targets)
    run = tmp_path / "run"
    cli("train", *SPARSE, "--target", "drae", "--run-dir", run)
    text = (run / "progress.csv").read_text()
    assert "tensor(" not in text
    import csv

    with (run / "progress.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert float(rows[-1]["target/rho_pi_mean"]) > 0


def test_drat_list_shows_a_slow_plugins_import_time(cli, tmp_path, monkeypatch):
    from conftest import add_env_plugin

    slow = "import time\ntime.sleep(1.3)\nFamily = object\n"
    add_env_plugin(monkeypatch, tmp_path, "slow-env", "slow_plugin", slow)
    text = " ".join(cli("list", "envs").output.split())
    assert "slow-env" in text and text.count("slow import") == 1, text  # built-ins: fast
    import sys

    del sys.modules["slow_plugin"]  # a new drat process imports it anew
    status = {r.name: r.status for r in discovery.list_plugins("envs")}
    assert status["slow-env"].startswith("ok, slow import: 1.")
    assert status["point-robot"] == "ok"


def test_drat_checks_trial_of_select_finds_a_broken_batch():
    from drat_cli.relabel_probe import ZeroCritic, probe_family, select_problems, synthetic_store

    for name in ("air", "htr", "return"):
        rel = discovery.load("relabelers", name)()
        family = probe_family(rel)
        batch = rel.select(
            family, synthetic_store(family, np.random.default_rng(0)), family.train_ids,
            np.random.default_rng(0), ZeroCritic(family.obs_dim, family.action_dim),
        )  # fmt: skip
        assert batch is not None and len(batch) > 0, name  # the trial exercises the check
        assert select_problems(rel) == [], name

    class Broken(AIRRelabel):
        def select(self, *args, **kwargs):
            b = super().select(*args, **kwargs)
            return dataclasses.replace(b, reward=b.reward.sum(axis=1))

    problems = select_problems(Broken())
    assert len(problems) == 1 and "reward has shape [" in problems[0], problems
    assert problems[0].startswith("`select(family, store, train_ids, rng, critic)` on a small")
    assert "synthetic store of sparse-point-robot returned a TransferBatch" in problems[0]
