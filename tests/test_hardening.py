"""Runs that survive bad numbers, concurrent use and damaged files (one test per finding).

Every refusal must be one clear paragraph with exit 2 (3 for NaN/inf), never a traceback,
and must leave an existing run directory byte for byte as it was.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from click.testing import CliRunner
from conftest import add_env_plugin, progress_numbers

from drat_cli import checkpoint, discovery
from drat_cli.cli import main
from drat_cli.runlock import LOCK_FILE, DirectoryLock, LockError

SMOKE = ("--env", "point-robot", "--method", "pearl", "--preset", "smoke", "--quiet")


def hashes(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(Path(folder).rglob("*"))
        if p.is_file()
    }


def one_paragraph(out: str) -> str:
    assert "Traceback" not in out, out
    return " ".join(out.split())


@pytest.mark.parametrize(
    ("base", "keys"),
    [
        ("pearl", ["policy_lr", "qf_lr", "vf_lr", "context_lr", "reward_scale"]),
        ("maml", ["inner_lr", "outer_lr"]),
        ("mql", ["lr", "adapt_lr"]),
    ],
)
def test_a_divergence_names_the_step_sizes_of_the_run_base(base, keys):
    from drat_cli.compose import compose
    from drat_cli.train import step_size_keys

    cfg = compose("point-robot", base, "none", "td", preset="smoke", overrides=[])
    assert step_size_keys(cfg.base) == [f"base.{k}" for k in keys]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One finished smoke run (2 iterations); tests work on copies of it."""
    run = tmp_path_factory.mktemp("trained") / "run"
    result = CliRunner().invoke(main, ["train", *SMOKE, "--run-dir", str(run)])
    assert result.exit_code == 0, result.output
    return run


@pytest.fixture
def run_copy(trained, tmp_path) -> Path:
    dest = tmp_path / "run"
    shutil.copytree(trained, dest)
    return dest


# -- 1. NaN and inf ------------------------------------------------------------------------
def test_nan_stops_training_before_anything_is_overwritten(cli, tmp_path):
    run = tmp_path / "run"
    # on the smoke preset, seed 0, this reward scale makes loss/qf inf at iteration 2
    out = cli(
        "train", *SMOKE, "--run-dir", run, "base.reward_scale=1e18", "run.iterations=3", expect=3
    ).output
    text = one_paragraph(out)
    assert "iteration 2" in text and "loss/qf = inf" in text and "not finite" in text
    assert "(base.policy_lr, base.qf_lr, base.vf_lr, base.context_lr, base.reward_scale)" in text
    assert str(run / "checkpoints" / "latest.pt") in text and "iteration 1" in text
    assert [int(r["iteration"]) for r in progress_numbers(run)] == [0, 1]  # no NaN row
    payload = checkpoint.load(run / "checkpoints" / "latest.pt")
    assert payload["iteration"] == 1 and checkpoint.nonfinite(payload, "") == []
    assert not (run / "checkpoints" / "iter_000002.pt").exists()
    cli("eval", run / "checkpoints" / "latest.pt", "--episodes", 1)  # the kept state loads


def test_eval_and_resume_refuse_nonfinite_weights_and_eval_json_is_valid(cli, run_copy):
    ckpt = run_copy / "checkpoints" / "latest.pt"
    cli("eval", ckpt, "--episodes", 1)
    text = (run_copy / "checkpoints" / "eval.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"bare {c} in eval.json"))
    payload = torch.load(ckpt, weights_only=True)
    name = next(iter(payload["base"]["agent"]))
    tensor = payload["base"]["agent"][name]
    tensor.view(-1)[0] = float("nan")
    checkpoint.save(ckpt, {k: v for k, v in payload.items() if not k.startswith("format")})
    before = hashes(run_copy)
    for args in (("eval", ckpt), ("train", "--resume", run_copy, "--quiet", "run.iterations=3")):
        text = one_paragraph(cli(*args, expect=2).output)
        assert "non-finite values" in text and name.split(".")[0] in text, text
    assert hashes(run_copy) == before


def test_eval_json_never_holds_bare_nan():
    from drat_cli.json_safe import json_safe

    doc = json_safe({"mean": float("nan"), "per_task": [1.0, float("inf")], "n": 2})
    assert json.dumps(doc, allow_nan=False) == '{"mean": null, "per_task": [1.0, null], "n": 2}'


# -- 2. locks ------------------------------------------------------------------------------
def test_a_run_directory_in_use_is_refused_with_the_holders_pid(cli, run_copy, tmp_path):
    before = hashes(run_copy)
    with DirectoryLock(run_copy, "run directory"):
        out = cli("train", "--resume", run_copy, "--quiet", "run.iterations=3", expect=2).output
        text = one_paragraph(out)
        assert f"PID {os.getpid()}" in text and "in use by another drat process" in text
    assert hashes(run_copy) == before  # the lock file this test made is removed on release
    assert not (run_copy / LOCK_FILE).exists()
    empty = tmp_path / "empty"  # a new run into a folder someone is about to use
    empty.mkdir()
    with DirectoryLock(empty, "run directory"):
        out = cli("train", *SMOKE, "--run-dir", empty, expect=2).output
        assert f"PID {os.getpid()}" in one_paragraph(out)
    assert [p.name for p in empty.iterdir()] == []
    (empty / LOCK_FILE).write_text("")  # a lock file drat found is emptied, never removed
    with DirectoryLock(empty, "run directory"):
        assert (empty / LOCK_FILE).read_text() == f"{os.getpid()}\n"
    assert (empty / LOCK_FILE).read_text() == ""
    out = cli("train", "--resume", empty, expect=2).output  # a refusal leaves no lock file
    assert "not a drat run directory" in one_paragraph(out)
    assert [p.name for p in empty.iterdir()] == [LOCK_FILE]
    (empty / LOCK_FILE).unlink()
    out = cli("train", "--resume", empty, expect=2).output
    assert [p.name for p in empty.iterdir()] == []


def test_the_early_lock_probe_refuses_a_held_directory_and_changes_nothing(tmp_path):
    """`drat train --resume` asks before importing torch; the probe writes nothing."""
    probe = DirectoryLock(tmp_path, "run directory")
    probe.refuse_if_held()  # no lock file: free, and none is made
    assert list(tmp_path.iterdir()) == []
    (tmp_path / LOCK_FILE).write_text("12345\n")  # a killed holder's PID is left as it is
    probe.refuse_if_held()
    assert (tmp_path / LOCK_FILE).read_text() == "12345\n"
    with DirectoryLock(tmp_path, "run directory"):
        with pytest.raises(LockError, match=f"in use by another drat process \\(PID {os.getpid()}"):
            probe.refuse_if_held()
    DirectoryLock(tmp_path, "run directory").acquire().release()  # the probe kept no lock


@pytest.mark.processes
def test_two_resumes_at_once_one_is_refused(run_copy):
    """Two real processes: the second is refused while the first trains; no row doubles.

    The second process imports drat while the first starts, then waits for a line on its
    stdin, sent once the first holds the lock, so that the test needs no long run."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    args = ["train", "--resume", str(run_copy), "--quiet", "run.iterations=4"]
    waiting = (
        "import sys\n"
        "from drat_cli.cli import main\n"
        "sys.stdin.readline()\n"
        f"main({args!r}, prog_name='drat')\n"
    )
    second = subprocess.Popen(
        [sys.executable, "-c", waiting],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    first = subprocess.Popen(
        [sys.executable, "-m", "drat_cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    lock = run_copy / LOCK_FILE
    deadline = time.monotonic() + 120

    def held() -> bool:
        try:
            return bool(lock.read_text().strip())
        except FileNotFoundError:  # not made yet (a run's lock file exists while it is held)
            return False

    while not held() and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert first.poll() is None, first.communicate()
    _, second_err = second.communicate("go\n", timeout=300)
    _, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err
    assert second.returncode == 2, second_err
    text = one_paragraph(second_err)
    assert f"PID {first.pid}" in text and "in use by another drat process" in text
    assert [int(r["iteration"]) for r in progress_numbers(run_copy)] == list(range(4))


@pytest.mark.processes
def test_a_sweep_directory_in_use_is_refused_and_a_held_run_is_never_deleted(cli, tmp_path):
    sweep = tmp_path / "sweep"
    grid = ("--env", "point-robot", "--method", "pearl", "--seeds", "1", "--preset", "smoke")
    sweep.mkdir()
    with DirectoryLock(sweep, "sweep directory"):
        text = one_paragraph(cli("sweep", *grid, "--sweep-dir", sweep, expect=2).output)
        assert f"PID {os.getpid()}" in text and "sweep directory" in text
    assert [p.name for p in sweep.iterdir()] == []  # not even sweep.json
    # a run that died before its first checkpoint, held by another trainer: the sweep
    # used to rmtree it; now the trainer it starts is refused and the run is left alone
    run = sweep / "point-robot" / "pearl" / "seed0"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text(
        cli(
            "config", "show", "--env", "point-robot", "--method", "pearl", "--preset", "smoke"
        ).output
    )
    with DirectoryLock(run, "run directory"):
        before = hashes(run)
        out = cli("sweep", *grid, "--sweep-dir", sweep, expect=2).output
        assert "1 run(s) of the sweep failed" in one_paragraph(out)
        assert hashes(run) == before
    log = (sweep / "point-robot" / "pearl" / "seed0.log").read_text()
    assert "in use by another drat process" in " ".join(log.split())


# -- 3. checkpoint validation --------------------------------------------------------------
def _damaged(payload: dict, how: str) -> dict:
    p = {k: v for k, v in payload.items() if not k.startswith("format")}
    if how.startswith("no "):
        path = how[3:].split(".")
        node = p
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]
    elif how == "mis-shaped":
        name = next(iter(p["base"]["agent"]))
        p["base"]["agent"][name] = torch.zeros(3, 3, 3)
    elif how == "bigger net in config":
        p["config"] = p["config"].replace("net_size: 32", "net_size: 64")
    elif how == "another family":
        p["config"] = p["config"].replace("name: point-robot\n", "name: sparse-point-robot\n")
    return p


@pytest.mark.parametrize(
    "how, needle",
    [
        ("no config", "lacks 'config'"),
        ("no base", "lacks 'base'"),
        ("no iteration", "lacks 'iteration'"),
        ("no base.agent", "base.agent is missing"),
        ("mis-shaped", "has shape [3, 3, 3]"),
        ("bigger net in config", "does not fit the agent"),
        ("another family", "written for another run"),
    ],
)
def test_damaged_checkpoints_are_refused_by_eval(cli, run_copy, how, needle):
    ckpt = run_copy / "checkpoints" / "iter_000001.pt"
    checkpoint.save(ckpt, _damaged(torch.load(ckpt, weights_only=True), how))
    before = hashes(run_copy)
    text = one_paragraph(cli("eval", ckpt, expect=2).output)
    assert needle in text, text
    assert hashes(run_copy) == before


@pytest.mark.parametrize(
    "how, needle",
    [
        ("no base.transfer", "base.transfer is missing"),
        ("no base.rng", "base.rng is missing"),
        ("no base.replay", "base.replay is missing"),
        ("no base.agent", "base.agent is missing"),
        ("mis-shaped", "has shape [3, 3, 3]"),
        ("another family", "its family 'sparse-point-robot' (config.yaml: 'point-robot')"),
    ],
)
def test_damaged_checkpoints_are_refused_by_resume(cli, run_copy, how, needle):
    ckpt = run_copy / "checkpoints" / "latest.pt"
    checkpoint.save(ckpt, _damaged(torch.load(ckpt, weights_only=True), how))
    before = hashes(run_copy)
    text = one_paragraph(cli("train", "--resume", run_copy, "run.iterations=3", expect=2).output)
    assert needle in text, text
    assert hashes(run_copy) == before


# -- 4. config ranges ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "override, needle",
    [
        ("base.meta_batch=0", "base.meta_batch=0 must be >= 1"),
        ("base.meta_batch=-3", "base.meta_batch=-3 must be >= 1"),
        ("base.batch_size=0", "base.batch_size=0 must be >= 1"),
        ("base.net_size=0", "base.net_size=0 must be >= 1"),
        ("base.net_size=-5", "base.net_size=-5 must be >= 1"),
        ("run.eval_every=0", "run.eval_every=0 must be >= 1"),
        ("run.threads=0", "run.threads=0 must be >= 1"),
        ("run.threads=-1", "run.threads=-1 must be >= 1"),
        ("base.replay_buffer_size=1", "must be >= horizon (horizon = 20)"),
        ("target.rho_max=-1", "target.rho_max=-1.0 must be > 0"),
        ("base.latent_dim=0", "base.latent_dim=0 must be >= 1"),
        ("run.iterations=0", "run.iterations=0 must be >= 1"),
        ("run.iterations=-1", "run.iterations=-1 must be >= 1"),
        ("run.checkpoint_every=-1", "run.checkpoint_every=-1 must be >= 0"),
        ("base.discount=-1", "base.discount=-1.0 must lie in [0, 1]"),
        ("base.discount=5", "base.discount=5.0 must lie in [0, 1]"),
        ("base.soft_target_tau=2", "base.soft_target_tau=2.0 must lie in (0, 1]"),
        ("target.horizon=0", "target.horizon=0 must be >= 1"),
        ("transfer.batch_size=-1", "transfer.batch_size=-1 must be >= 0"),
        ("base.policy_lr=inf", "base.policy_lr=inf must be a finite number > 0"),
        ("base.qf_lr=0", "base.qf_lr=0.0 must be > 0"),
        ("base.reward_scale=-inf", "base.reward_scale=-inf must be a finite number > 0"),
        ("base.kl_lambda=nan", "base.kl_lambda=nan must be a finite number >= 0"),
        ("base.encoder_hidden=[32,0]", "element 1 (0) must be >= 1"),
    ],
)
def test_config_values_are_range_checked_before_the_run_directory_exists(
    cli, tmp_path, override, needle
):
    run = tmp_path / "run"
    args = ("--env", "point-robot", "--method", "drat", "--preset", "smoke", "--quiet")
    text = one_paragraph(cli("train", *args, "--run-dir", run, override, expect=2).output)
    assert "invalid config value" in text and needle in text, text
    assert not run.exists()


@pytest.mark.parametrize(
    "content, needle",
    [
        (b"base: 5\n", "`base` must be a mapping"),
        (b"base:\n  net_size: \xff\xfe\n", "is not UTF-8 text"),
        (b"base: &x {encoder_hidden: [*x]}\n", "refers to itself through a YAML alias"),
    ],
)
def test_bad_config_files_are_clear_errors(cli, tmp_path, content, needle):
    f = tmp_path / "mine.yaml"
    f.write_bytes(content)
    run = tmp_path / "run"
    text = one_paragraph(cli("train", *SMOKE, "--config", f, "--run-dir", run, expect=2).output)
    assert needle in text and str(f) in text, text
    assert not run.exists()


def test_a_plugin_config_gets_the_same_range_checks():
    from drat_cli.envs.locomotion import HopperParamsConfig
    from drat_cli.ranges import declared_ranges

    ranges = declared_ranges(HopperParamsConfig)  # inherited from two base dataclasses
    assert ranges["n_train_tasks"] == ">= 1" and ranges["log_scale_limit"] == ">= 0"


def _outside(spec: str):
    """A value outside `spec` (a choice, a comparison or an interval of numbers), or None
    where its bound is named (`>= horizon`)."""
    import re

    if spec.startswith("{"):
        return "bogus"
    m = re.match(r"^(>=|>|<=|<)\s*(\S+)$", spec)
    if m:
        op, raw = m.groups()
        if not re.match(r"^-?[\d.]+$", raw):
            return None
        return float(raw) - 1 if op.startswith(">") else float(raw) + 1
    hi = spec.strip("[]()").split(",")[1]
    return float(hi) + 1


@pytest.mark.parametrize("group", ["drat.relabelers", "drat.targets"])
def test_relabelers_and_targets_built_directly_check_their_ranges(group):
    """A built-in built from Python (`Target(cfg)`, no composed config) refuses every value
    outside its Config's RANGES, naming the key, the value and the range."""
    from dataclasses import replace

    from drat_cli.ranges import declared_ranges

    checked = 0
    for name in discovery.names(group):
        if not discovery.is_builtin(discovery.entry_point(group, name)):
            continue
        cls = discovery.load(group, name)
        for key, spec in declared_ranges(cls.Config).items():
            bad = _outside(spec)
            if bad is None:
                continue
            default = getattr(cls.Config(), key)
            bad = [bad] if isinstance(default, list) else bad
            with pytest.raises(ValueError) as err:
                cls(replace(cls.Config(), **{key: bad}))
            section = "relabel" if group == "drat.relabelers" else "target"
            text = str(err.value)
            assert f"{section}.{key}={bad!r}" in text and spec.strip("{}") in text, text
            checked += 1
    assert checked > 10


# -- 5. a run that died before its first checkpoint ----------------------------------------
def test_a_run_that_died_before_its_first_checkpoint_restarts_in_place(
    cli, crash, tmp_path, trained
):
    run = tmp_path / "run"
    crash("before-checkpoint", 0, "train", *SMOKE, "--run-dir", run)
    assert (run / "config.yaml").is_file() and not (run / "checkpoints" / "latest.pt").exists()
    assert len(progress_numbers(run)) == 1  # row 0 was written before the kill
    before = hashes(run)
    text = one_paragraph(cli("train", *SMOKE, "--run-dir", run, expect=2).output)
    assert f"drat train --resume {run}" in text and "starts again from iteration 0" in text
    assert hashes(run) == before
    out = cli("train", "--resume", run, "--quiet").output
    assert "starting it again from iteration 0" in one_paragraph(out)
    assert progress_numbers(run) == progress_numbers(trained)


def test_a_restart_never_deletes_files_drat_did_not_write(cli, crash, tmp_path):
    """A copied config.yaml beside the user's own files, and a real run that died before its
    first checkpoint with a user's file added: both refused, every file kept, no lock left."""
    folder = tmp_path / "mine"
    (folder / "plots").mkdir(parents=True)
    (folder / "tb").mkdir()
    config = cli("config", "show", "--env", "point-robot", "--method", "pearl", "--preset", "smoke")
    (folder / "config.yaml").write_text(config.output)
    (folder / "plots" / "mine.png").write_bytes(b"a user's figure")
    (folder / "tb" / "mine.tfevents").write_bytes(b"a user's events")
    (folder / ".notes.tmp").write_text("a user's temporary file")
    before = hashes(folder)
    text = one_paragraph(cli("train", "--resume", folder, "--quiet", expect=2).output)
    assert "files drat did not write" in text, text
    for name in ("plots/mine.png", "tb/mine.tfevents", ".notes.tmp"):
        assert name in text, text
    assert hashes(folder) == before
    assert sorted(p.name for p in folder.iterdir()) == [".notes.tmp", "config.yaml", "plots", "tb"]

    run = tmp_path / "run"
    crash("before-checkpoint", 0, "train", *SMOKE, "--run-dir", run)
    (run / "plots").mkdir(exist_ok=True)
    (run / "plots" / "mine.png").write_bytes(b"a user's figure")
    (run / LOCK_FILE).unlink()  # the kill's PID in it: emptied by the next user, as it should
    before = hashes(run)
    text = one_paragraph(cli("train", "--resume", run, "--quiet", expect=2).output)
    assert "files drat did not write (plots/mine.png)" in text, text
    assert hashes(run) == before
    (run / "plots" / "mine.png").unlink()
    out = cli("train", "--resume", run, "--quiet").output  # drat's own files only: restarts
    assert "starting it again from iteration 0" in one_paragraph(out)
    listed = (run / ".drat-files").read_text().splitlines()
    assert {"config.yaml", "metadata.json", "progress.csv", "checkpoints/latest.pt"} <= set(listed)
    assert "checkpoints/iter_000001.pt" in listed  # each snapshot is recorded before it is written


# -- 6. snapshots and temporary files ------------------------------------------------------
def test_a_kill_after_the_checkpoint_never_loses_a_snapshot(cli, crash, tmp_path, trained):
    run = tmp_path / "run"
    crash("after-checkpoint", 1, "train", *SMOKE, "--run-dir", run, "run.iterations=3")
    ckpts = run / "checkpoints"
    assert (ckpts / "iter_000001.pt").is_file()  # written before latest.pt of iteration 1
    stale = ckpts / ".latest.pt.abc123.tmp"
    stale.write_bytes(b"half a checkpoint")
    cli("train", "--resume", run, "--quiet")
    assert not stale.exists()
    assert sorted(p.name for p in ckpts.iterdir()) == [
        "iter_000000.pt",
        "iter_000001.pt",
        "iter_000002.pt",
        "latest.pt",
    ]
    assert progress_numbers(run)[:2] == progress_numbers(trained)


# -- 7. --resume and an edited config.yaml -------------------------------------------------
@pytest.mark.parametrize(
    "old, new, keys",
    [
        ("policy_lr: 0.0003", "policy_lr: 0.001", ["base.policy_lr"]),
        ("discount: 0.99", "discount: 0.9", ["base.discount"]),
        ("seed: 0", "seed: 7", ["run.seed"]),
        ("net_size: 32", "net_size: 64", ["base.net_size"]),
        ("threads: 1", "threads: 2", ["run.threads"]),
        # another family: one line says so, not the whole config diff
        ("name: point-robot\n", "name: sparse-point-robot\n", ["family 'point-robot'"]),
    ],
)
def test_resume_refuses_an_edited_config(cli, run_copy, old, new, keys):
    cfg = run_copy / "config.yaml"
    assert old in cfg.read_text()
    cfg.write_text(cfg.read_text().replace(old, new, 1))
    before = hashes(run_copy)
    text = one_paragraph(cli("train", "--resume", run_copy, "run.iterations=3", expect=2).output)
    if keys[0].startswith("family"):
        assert "was written by another kind of run" in text and "env.goal_radius" not in text
        assert f"its {keys[0]} (config.yaml: 'sparse-point-robot')" in text, text
    else:
        assert "no longer describes the run" in text
        for key in keys:
            assert f"{key}:" in text, (key, text)
    assert hashes(run_copy) == before


def test_resume_overrides_and_iteration_counts(cli, run_copy):
    before = hashes(run_copy)
    text = one_paragraph(cli("train", "--resume", run_copy, "run.seed=7", expect=2).output)
    assert "'run.seed=7'" in text and "run.iterations" in text
    text = one_paragraph(cli("train", "--resume", run_copy, "run.iterations=1", expect=2).output)
    assert "already done 2 iterations" in text and "run.iterations=3" in text
    out = one_paragraph(cli("train", "--resume", run_copy, "--quiet").output)
    assert "already finished its 2 iterations" in out
    assert hashes(run_copy) == before  # config.yaml not rewritten by any of these
    cli("train", "--resume", run_copy, "--quiet", "run.iterations=3", "run.eval_every=2")
    cfg = yaml.safe_load((run_copy / "config.yaml").read_text())
    assert cfg["run"]["iterations"] == 3 and cfg["run"]["eval_every"] == 2


def test_seed_option_and_override_must_agree(cli):
    show = ("config", "show", "--env", "point-robot", "--preset", "smoke")
    text = one_paragraph(cli(*show, "--seed", "3", "run.seed=4", expect=2).output)
    assert "--seed 3" in text and "run.seed=4" in text
    assert yaml.safe_load(cli(*show, "--seed", "3", "run.seed=3").output)["run"]["seed"] == 3


# -- 8. unusable run directories ----------------------------------------------------------
def test_unusable_run_directories_are_clear_errors(cli, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    text = one_paragraph(cli("train", *SMOKE, "--run-dir", afile / "sub", expect=2).output)
    assert "is a file, not a directory" in text and str(afile) in text
    assert afile.read_text() == "not a folder"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_parent_is_a_clear_error(cli, tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        text = one_paragraph(cli("train", *SMOKE, "--run-dir", parent / "run", expect=2).output)
        assert "is not writable" in text
    finally:
        parent.chmod(0o755)


def test_a_folder_that_cannot_be_created_is_a_clear_error(cli, tmp_path, monkeypatch):
    def refuse(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "mkdir", refuse)
    text = one_paragraph(cli("train", *SMOKE, "--run-dir", tmp_path / "run", expect=2).output)
    assert "cannot create run directory" in text and "Permission denied" in text


# -- 9. plugins that exit, pickles ---------------------------------------------------------
def test_a_plugin_calling_sys_exit_is_listed_as_failed(cli, tmp_path, monkeypatch):
    add_env_plugin(monkeypatch, tmp_path, "exiting", "exiting_plugin", "import sys\nsys.exit(3)\n")
    out = cli("list", "envs").output
    text = " ".join(out.split())
    assert "exiting" in text and "SystemExit" in text and "point-robot" in text
    with pytest.raises(discovery.PluginError, match="SystemExit"):
        discovery.load("envs", "exiting")


def test_a_plain_pickle_is_not_loaded_and_torchs_advice_is_not_repeated(cli, tmp_path):
    f = tmp_path / "model.pt"
    f.write_bytes(pickle.dumps({"weights": [1.0, 2.0]}))
    text = one_paragraph(cli("eval", f, expect=2).output)
    assert "not a drat checkpoint" in text and "never unpickles" in text
    assert "weights_only" not in text


# -- 10. small things ----------------------------------------------------------------------
def test_training_prints_one_plain_line_per_iteration_off_a_terminal(cli, tmp_path):
    args = ("--env", "point-robot", "--method", "pearl", "--preset", "smoke")
    out = cli("train", *args, "--run-dir", tmp_path / "r").output
    lines = [line for line in out.splitlines() if line.startswith("iteration ")]
    assert [line.split(" · ")[0] for line in lines] == ["iteration 1/2", "iteration 2/2"]
    assert "env steps" in lines[0] and "ETA" in lines[0]
    assert "finished 2/2 iterations: env steps" in " ".join(out.split())  # the same count


def test_sweep_seeds_take_counts_ranges_and_lists(tmp_path):
    from drat_cli.config import ConfigError
    from drat_cli.sweep import parse_seeds, write_spec

    assert parse_seeds("3") == [0, 1, 2]
    assert parse_seeds("3-5") == [3, 4, 5]
    assert parse_seeds("0,2,7") == [0, 2, 7]
    assert parse_seeds("0,4-6") == [0, 4, 5, 6]
    for bad in ("0", "5-3", "a", "1,,2", "-1"):
        with pytest.raises(ConfigError, match="--seeds"):
            parse_seeds(bad)
    with pytest.raises(ConfigError, match="for seed 0 alone write --seeds 0-0"):
        parse_seeds("0")
    spec = {"envs": ["e"], "methods": ["m"], "seeds": 2, "preset": None, "overrides": []}
    (tmp_path / "sweep.json").write_text(json.dumps(spec))  # a sweep of older drat
    grown = write_spec(tmp_path, {**spec, "seeds": [3, 4]})
    assert grown["seeds"] == [0, 1, 3, 4]
    assert json.loads((tmp_path / "sweep.json").read_text())["seeds"] == [0, 1, 3, 4]


def test_a_checkpoint_from_before_hfr_moves_still_resumes(cli, run_copy, tmp_path):
    """Checkpoints written before HFR's moves lack the encoder buffers' pre-clear contents
    and the first movable episode: they resume, to the numbers of a current checkpoint."""
    current = tmp_path / "current"
    shutil.copytree(run_copy, current)
    latest = run_copy / "checkpoints" / "latest.pt"
    payload = torch.load(latest, weights_only=True)
    dropped = []

    def strip(tree, path=""):
        if isinstance(tree, dict):
            for key in [k for k in tree if k in checkpoint.OPTIONAL_SINCE_V2]:
                dropped.append(f"{path}.{key}")
                del tree[key]
            for key, value in tree.items():
                strip(value, f"{path}.{key}")

    strip(payload)
    assert len(dropped) >= 4, dropped
    torch.save(payload, latest)
    for run in (run_copy, current):
        cli("train", "--resume", run, "--quiet", "run.iterations=3")
    assert progress_numbers(run_copy) == progress_numbers(current)
    assert len(progress_numbers(run_copy)) == 3
