"""End-to-end CLI behaviour of train / eval / resume on the smoke preset."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from conftest import progress_numbers

from drat_cli import checkpoint
from drat_cli.train import FAULT_POINTS

SMOKE = ("--env", "point-robot", "--method", "pearl", "--preset", "smoke", "--quiet")


def drat_subprocess(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "drat_cli", *map(str, args)],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=300,
    )


@pytest.mark.plots
def test_run_directory_contents(cli, tmp_path):
    run = tmp_path / "run"
    cli("train", *SMOKE, "--run-dir", run)
    assert (run / "config.yaml").is_file()
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["env"]["name"] == "point-robot" and cfg["run"]["iterations"] == 2
    meta = json.loads((run / "metadata.json").read_text())
    assert meta["plugins"]["base"]["name"] == "pearl"
    assert meta["plugins"]["env"]["distribution"] == "drat-cli"
    assert "start_time" in meta and "command" in meta
    rows = progress_numbers(run)
    assert [int(r["iteration"]) for r in rows] == [0, 1]
    assert int(rows[1]["env_steps"]) > int(rows[0]["env_steps"]) > 0
    for key in ("eval/return_test", "eval/return_train", "loss/qf", "loss/policy"):
        assert key in rows[0]
    assert (run / "checkpoints" / "latest.pt").is_file()
    assert (run / "checkpoints" / "iter_000000.pt").is_file()  # smoke keeps every iteration
    assert (run / "plots" / "returns.png").is_file()
    payload = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    assert payload["format"] == "drat-checkpoint" and payload["iteration"] == 1


def test_same_seed_same_numbers_and_other_seed_differs(cli, tmp_path):
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        cli("train", *SMOKE, "--seed", seed, "--run-dir", tmp_path / name)
    a, b, c = (progress_numbers(tmp_path / n) for n in "abc")
    assert a == b
    assert a != c
    assert not (tmp_path / "a" / "plots").exists()  # DRAT_NO_PLOTS, which conftest sets


@pytest.mark.processes
def test_resume_after_kill_matches_uninterrupted_run(cli, crash, tmp_path):
    """The one real kill of a training process (os._exit(137) at a fault point; the other
    kill tests crash in-process): its run directory is the one a simulated crash at the
    same point leaves, and resuming it gives the uninterrupted run's numbers."""
    straight = tmp_path / "straight"
    cli("train", *SMOKE, "--run-dir", straight, "run.iterations=4")
    killed, simulated = tmp_path / "killed", tmp_path / "simulated"
    proc = subprocess.Popen(
        [sys.executable, "-m", "drat_cli", "train", *SMOKE, "--run-dir", killed]
        + ["run.iterations=4"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "DRAT_FAULT": "before-checkpoint:1"},
    )
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 137, err
    crash("before-checkpoint", 1, "train", *SMOKE, "--run-dir", simulated, "run.iterations=4")
    files = sorted(str(p.relative_to(killed)) for p in killed.rglob("*"))
    assert files == sorted(str(p.relative_to(simulated)) for p in simulated.rglob("*"))
    assert "plots" not in files and "checkpoints/iter_000001.pt" not in files, files
    for run, pid in ((killed, proc.pid), (simulated, os.getpid())):
        assert (run / ".drat.lock").read_text() == f"{pid}\n"  # a kill never empties it
    for name in ("checkpoints/latest.pt", "checkpoints/iter_000000.pt", "config.yaml"):
        assert (killed / name).read_bytes() == (simulated / name).read_bytes(), name
    assert len(progress_numbers(killed)) == 2  # rows 0 and 1 were written before the kill
    assert progress_numbers(killed) == progress_numbers(simulated)
    cli("train", "--resume", killed, "--quiet")
    assert progress_numbers(killed) == progress_numbers(straight)


def test_resume_after_a_crash_at_each_fault_point_matches_uninterrupted_run(cli, crash, tmp_path):
    straight = tmp_path / "straight"
    cli("train", *SMOKE, "--run-dir", straight, "run.iterations=4")
    for point in FAULT_POINTS:
        crashed = tmp_path / point
        crash(point, 1, "train", *SMOKE, "--run-dir", crashed, "run.iterations=4")
        assert len(progress_numbers(crashed)) == 2  # rows 0 and 1 were written before
        snapshot = (crashed / "checkpoints" / "iter_000001.pt").exists()
        assert snapshot == (point != "before-checkpoint"), point
        latest = torch.load(crashed / "checkpoints" / "latest.pt", weights_only=True)
        assert latest["iteration"] == (1 if point == "after-checkpoint" else 0), point
        cli("train", "--resume", crashed, "--quiet")
        assert progress_numbers(crashed) == progress_numbers(straight), point


def test_resume_with_more_iterations_equals_longer_run(cli, tmp_path):
    cli("train", *SMOKE, "--run-dir", tmp_path / "four", "run.iterations=4")
    cli("train", *SMOKE, "--run-dir", tmp_path / "two")
    cli("train", "--resume", tmp_path / "two", "--quiet", "run.iterations=4")
    assert progress_numbers(tmp_path / "two") == progress_numbers(tmp_path / "four")
    assert yaml.safe_load((tmp_path / "two" / "config.yaml").read_text())["run"]["iterations"] == 4


def test_eval_is_reproducible_with_seed_and_writes_json(cli, tmp_path):
    run = tmp_path / "run"
    cli("train", *SMOKE, "--run-dir", run)
    ckpt = run / "checkpoints" / "latest.pt"
    out1 = cli("eval", ckpt, "--seed", 7, "--episodes", 2).output
    first = json.loads((run / "checkpoints" / "eval.json").read_text())
    cli("eval", ckpt, "--seed", 7, "--episodes", 2)
    second = json.loads((run / "checkpoints" / "eval.json").read_text())
    assert first["per_task"] == second["per_task"] and first["mean"] == second["mean"]
    assert len(first["per_task"]) == 4 and "mean ± std" in out1
    cli("eval", ckpt, "--seed", 8, "--episodes", 2)
    third = json.loads((run / "checkpoints" / "eval.json").read_text())
    assert third["per_task"] != first["per_task"]  # start states differ with the seed
    cli("eval", ckpt, "--tasks", "train", "--seed", 7)
    train_eval = json.loads((run / "checkpoints" / "eval.json").read_text())
    assert train_eval["split"] == "train"
    assert all(t < 8 for t in train_eval["task_ids"])


def test_eval_of_kept_checkpoint_without_buffers(cli, tmp_path):
    run = tmp_path / "run"
    cli("train", *SMOKE, "--run-dir", run)
    cli("eval", run / "checkpoints" / "iter_000000.pt", "--episodes", 1)
    assert json.loads((run / "checkpoints" / "eval.json").read_text())["iteration"] == 0


# -- error paths --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "args, needles",
    [
        (
            ("--env", "point-robto"),
            ["unknown env 'point-robto'", "did you mean 'point-robot'", "sparse-point-robot"],
        ),
        (("--env", "point-robot", "--base", "perl"), ["unknown base 'perl'", "'pearl'"]),
        (("--env", "point-robot", "--relabel", "nne"), ["unknown relabeler 'nne'", "'none'"]),
        (("--env", "point-robot", "--target", "tdd"), ["unknown target 'tdd'", "'td'"]),
        (
            ("--env", "point-robot", "--preset", "quik"),
            ["unknown preset 'quik'", "'quick'", "smoke"],
        ),
        (
            ("--env", "point-robot", "base.meta_bach=3"),
            ["unknown config key 'base.meta_bach'", "'base.meta_batch'"],
        ),
        (("--env", "point-robot", "base.meta_batch=abc"), ["base.meta_batch", "abc"]),
        (("--env", "point-robot", "meta_batch"), ["'meta_batch'", "key=value"]),
        (
            ("--env", "point-robot", "--config", "/nonexistent.yaml"),
            ["/nonexistent.yaml", "does not exist"],
        ),
        (("--env", "point-robot", "--backend", "mujocoo"), ["unknown backend 'mujocoo'"]),
        (
            ("--env", "point-robot", "base.critic_reward=sparse"),
            ["critic_reward", "'sparse'", "family, dense"],
        ),
        ((), ["--env is required", "point-robot"]),
    ],
)
def test_bad_input_is_one_clear_error(cli, tmp_path, args, needles):
    run = tmp_path / "run"
    result = (
        cli("train", *args, "--preset", "smoke", "--quiet", "--run-dir", run, expect=2)
        if "--preset" not in args
        else cli("train", *args, "--quiet", "--run-dir", run, expect=2)
    )
    text = result.output
    assert "Traceback" not in text
    for needle in needles:
        assert needle in text, (needle, text)
    assert not run.exists()


def test_wrong_backend_pairing(cli, tmp_path):
    result = cli("train", *SMOKE, "--backend", "mujoco", "--run-dir", tmp_path / "r", expect=2)
    assert "point-robot" in result.output and "analytic" in result.output


def test_existing_run_directory_is_not_touched(cli, tmp_path):
    run = tmp_path / "run"
    cli("train", *SMOKE, "--run-dir", run)
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file()}
    result = cli("train", *SMOKE, "--run-dir", run, expect=2)
    assert "already exists" in result.output and "--resume" in result.output
    assert before == {p: p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file()}


def test_resume_errors(cli, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "not a drat run directory" in cli("train", "--resume", empty, expect=2).output
    run = tmp_path / "run"
    cli("train", *SMOKE, "--run-dir", run)
    out = cli("train", "--resume", run, "--env", "point-robot", expect=2).output
    assert "--env" in out and "own config" in out
    out = cli("train", "--resume", run, "base.meta_batch=2", expect=2).output
    assert "base.meta_batch=2" in out and "run.*" in out
    (run / "checkpoints" / "latest.pt").unlink()
    assert "no checkpoint to resume" in cli("train", "--resume", run, expect=2).output


def test_eval_rejects_bad_checkpoints(cli, tmp_path):
    run = tmp_path / "run"
    cli("train", *SMOKE, "--run-dir", run)
    good = (run / "checkpoints" / "latest.pt").read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good[: len(good) // 2])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    old = tmp_path / "old.pt"
    payload = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    payload["format_version"] = 99
    torch.save(payload, old)
    cases = {
        truncated: "truncated",
        foreign: "not a drat checkpoint",
        text: "not a readable drat checkpoint",
        old: "format version 99",
        tmp_path / "missing.pt": "does not exist",
        run: "is a folder",
    }
    for path, needle in cases.items():
        out = cli("eval", path, expect=2).output
        assert needle in out and "Traceback" not in out, (path, out)
    assert (
        "--episodes must be at least 1"
        in cli("eval", run / "checkpoints" / "latest.pt", "--episodes", 0, expect=2).output
    )


def test_config_show_prints_resolved_yaml(cli):
    out = cli(
        "config", "show", "--env", "point-robot", "--preset", "smoke", "base.meta_batch=3"
    ).output
    cfg = yaml.safe_load(out)
    assert cfg["base"]["meta_batch"] == 3
    assert cfg["base"]["reward_scale"] == 100.0  # from registry/envs/point-robot.yaml
    assert cfg["base"]["net_size"] == 32  # from the smoke preset


def test_quiet_off_shows_live_display(cli, tmp_path):
    out = cli(
        "train", "--env", "point-robot", "--preset", "smoke", "--run-dir", tmp_path / "r"
    ).output
    assert "iteration" in out and "env steps" in out and "ETA" in out


def test_module_entry_point(tmp_path):
    proc = drat_subprocess("--version")
    assert proc.returncode == 0 and "drat" in proc.stdout
    assert Path(tmp_path).exists()


@pytest.mark.parametrize(
    ("method", "extra"),
    [
        pytest.param("drat", (), id="drat"),
        pytest.param("air", (), id="air"),  # AIR's pool of relabelled trajectories
        pytest.param("hfr", (), id="hfr"),  # moves episodes between tasks' buffers
        pytest.param("hfr", ("relabel.move=false",), id="hfr-copy"),
        pytest.param("htr", (), id="htr"),
    ],
)
def test_resume_restores_transfer_state(cli, crash, tmp_path, method, extra):
    """Relabeler state, ρ_l, the dynamics model and its optimiser survive a kill."""
    args = ("--env", "point-robot", "--method", method, "--preset", "smoke", "--quiet")
    cli("train", *args, "--run-dir", tmp_path / "straight", "run.iterations=4", *extra)
    killed = tmp_path / "killed"
    crash("after-checkpoint", 1, "train", *args, "--run-dir", killed, "run.iterations=4", *extra)
    assert len(progress_numbers(killed)) == 2
    cli("train", "--resume", killed, "--quiet")
    straight = progress_numbers(tmp_path / "straight")
    assert progress_numbers(killed) == straight
    assert float(straight[-1]["transfer/trajectories"]) > 0
    if method in ("drat", "air"):  # the resumed run's D_j: AIR's pool, as the straight run's
        pools = [
            checkpoint.load(run / "checkpoints" / "latest.pt")["base"]["transfer"]["relabeler"]
            for run in (tmp_path / "straight", killed)
        ]
        assert pools[0].keys() == pools[1].keys() == {"seen", "pool_episode", "pool_target"}
        assert all(
            torch.equal(torch.as_tensor(pools[0][k]), torch.as_tensor(pools[1][k]))
            for k in pools[0]
        )
        assert len(pools[0]["pool_episode"]) > 0
