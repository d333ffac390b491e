"""Sizes that cannot fit, a full disk, SIGINT and SIGTERM: one line each, a documented exit
code, and either no run directory at all or a last good checkpoint that resumes exactly."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from conftest import progress_numbers

from drat_cli import checkpoint, discovery, preflight
from drat_cli.cli import main
from drat_cli.compose import compose
from drat_cli.config import ConfigError

SMOKE = ("--env", "point-robot", "--method", "pearl", "--preset", "smoke", "--quiet")


def one_line(out: str) -> str:
    assert "Traceback" not in out, out
    text = " ".join(out.split())
    assert text.count("error:") == 1, out
    return text


@pytest.fixture(scope="module")
def trained3(tmp_path_factory) -> Path:
    """An uninterrupted 3-iteration smoke run, the reference for every resume below."""
    run = tmp_path_factory.mktemp("failures") / "run"
    out = CliRunner().invoke(main, ["train", *SMOKE, "--run-dir", str(run), "run.iterations=3"])
    assert out.exit_code == 0, out.output
    return run


# -- sizes ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "override, key",
    [
        ("base.batch_size=100000000000", "base.batch_size=100000000000"),
        ("base.embedding_batch_size=50000000000", "base.embedding_batch_size=50000000000"),
        ("base.net_size=2000000", "base.net_size=2000000"),
        ("base.meta_batch=100000000", "base.meta_batch=100000000"),
    ],
)
def test_a_size_that_cannot_fit_is_refused_before_the_run_directory_exists(
    cli, tmp_path, override, key
):
    run = tmp_path / "run"
    text = one_line(cli("train", *SMOKE, "--run-dir", run, override, expect=2).output)
    assert f"{key} makes the difference" in text, text
    assert "this machine has available" in text and "nothing was allocated" in text
    assert not run.exists()


def test_the_estimate_names_the_part_and_the_available_memory():
    cfg = compose("hopper-params", "pearl", "none", "td", preset="cpu")
    from drat_cli.bases.pearl.base import PearlConfig

    parts = preflight.estimate(cfg, 11, 3, 200)
    total = sum(parts.values())
    preflight.check_memory(cfg, 11, 3, 200, PearlConfig, available=int(total) + 1)
    with pytest.raises(ConfigError) as err:
        preflight.check_memory(cfg, 11, 3, 200, PearlConfig, available=int(total) - 1)
    text = str(err.value)
    assert "more than the" in text and "this machine has available" in text


def test_no_built_in_preset_is_refused_on_the_projects_machine():
    """24 GB, the machine this project runs on: every family, base and shipped preset fits
    (a false refusal would be worse than the traceback it replaces)."""
    for env in discovery.names("envs"):
        family = discovery.load("envs", env)()
        for base in ("pearl", "maml", "mql"):
            config_cls = discovery.load("bases", base).Config
            for preset in ("smoke", "quick", "cpu", "paper"):
                cfg = compose(env, base, "none", "td", preset=preset)
                dims = (family.obs_dim, family.action_dim, family.max_path_length)
                preflight.check_memory(cfg, *dims, config_cls, available=24 * 10**9)


def test_a_seed_outside_32_bits_is_refused_by_name(cli, tmp_path):
    for seed in ("99999999999999999999", "4294967296", "-1"):
        out = cli("train", *SMOKE, "--run-dir", tmp_path / "r", f"run.seed={seed}", expect=2)
        assert f"run.seed={seed} must lie in [0, 4294967296)" in one_line(out.output)
    assert not (tmp_path / "r").exists()


def test_a_meta_batch_larger_than_the_train_tasks_is_explained(cli, tmp_path):
    out = cli("train", *SMOKE, "--run-dir", tmp_path / "r", "base.meta_batch=20").output
    text = " ".join(out.split())
    assert "base.meta_batch=20 exceeds the 8 train tasks" in text
    assert "with replacement" in text  # PEARL's code draws a step's tasks so


# -- a full disk ---------------------------------------------------------------------------
def _assert_resumes_exactly(cli, run: Path, reference: Path) -> None:
    cli("train", "--resume", run, "--quiet")
    assert progress_numbers(run) == progress_numbers(reference)


def test_a_full_disk_is_one_line_and_the_last_checkpoint_resumes(
    cli, tmp_path, monkeypatch, trained3
):
    """ENOSPC simulated at the write of iteration 1's checkpoint (torch reports a failed
    write as its own RuntimeError; drat names the OSError behind it)."""
    run = tmp_path / "run"
    real_save, real_write = checkpoint.save, checkpoint._KeepsWriteErrors.write
    failing: list[bool] = []
    fired: list[bool] = []  # the disk fills once; the resume below finds space again

    def write(self, data):
        if failing:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(self, data)

    def save(path, payload):
        failing.clear()
        if Path(path).name == "latest.pt" and payload["iteration"] == 1 and not fired:
            failing.append(True)
            fired.append(True)
        return real_save(path, payload)

    monkeypatch.setattr(checkpoint._KeepsWriteErrors, "write", write)
    monkeypatch.setattr(checkpoint, "save", save)
    out = cli("train", *SMOKE, "--run-dir", run, "run.iterations=3", expect=4).output
    failing.clear()
    text = one_line(out)
    assert "the disk is full (No space left on device)" in text, text
    assert "latest.pt" in text and "(iteration 0)" in text and "drat train --resume" in text
    assert torch.load(run / "checkpoints" / "latest.pt", weights_only=True)["iteration"] == 0
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.endswith(".tmp")]
    _assert_resumes_exactly(cli, run, trained3)


def _mount_tmpfs(where: Path, size: str) -> bool:
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)])
    return done.returncode == 0


def test_a_real_full_disk_on_a_small_tmpfs(cli, tmp_path, monkeypatch, trained3):
    """The disk fills up after iteration 0's checkpoint (a file takes the rest of a small
    tmpfs); iteration 1's writes fail with the kernel's own ENOSPC."""
    mnt = tmp_path / "small"
    if not _mount_tmpfs(mnt, "16m"):
        pytest.skip("mounting a tmpfs needs root and mount(8) (the simulated test covers it)")
    try:
        from drat_cli import train

        real = train.inject_fault

        def fill_after_first_checkpoint(point: str, iteration: int) -> None:
            if point == "after-checkpoint" and iteration == 0:
                free = shutil.disk_usage(mnt).free
                with open(mnt / "filler", "wb") as fh:
                    try:
                        fh.write(b"\0" * free)
                    except OSError:
                        pass
            real(point, iteration)

        monkeypatch.setattr(train, "inject_fault", fill_after_first_checkpoint)
        run = mnt / "run"
        out = cli("train", *SMOKE, "--run-dir", run, "run.iterations=3", expect=4).output
        text = one_line(out)
        assert "the disk is full" in text and "(iteration 0)" in text, text
        monkeypatch.setattr(train, "inject_fault", real)
        (mnt / "filler").unlink()
        _assert_resumes_exactly(cli, run, trained3)
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


# -- signals -------------------------------------------------------------------------------
def test_sigint_during_training_names_the_iteration_and_resumes(
    cli, tmp_path, monkeypatch, trained3
):
    from drat_cli.bases.pearl.base import Pearl

    real = Pearl.train_iteration

    def interrupted(self, it):
        if it == 1:
            raise KeyboardInterrupt
        return real(self, it)

    monkeypatch.setattr(Pearl, "train_iteration", interrupted)
    run = tmp_path / "run"
    out = cli("train", *SMOKE, "--run-dir", run, "run.iterations=3", expect=130).output
    text = one_line(out)
    assert "interrupted (SIGINT) at iteration 1" in text, text
    assert f"resume with `drat train --resume {run}`" in text.lower()
    assert "(iteration 0)" in text and "exit code 130" in text
    monkeypatch.setattr(Pearl, "train_iteration", real)
    _assert_resumes_exactly(cli, run, trained3)


def test_sigint_before_the_run_starts_leaves_no_run_directory(cli, tmp_path, monkeypatch):
    from drat_cli import train

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "build", interrupted)
    run = tmp_path / "run"
    text = one_line(cli("train", *SMOKE, "--run-dir", run, expect=130).output)
    assert "interrupted (SIGINT)" in text
    assert not run.exists()


@pytest.mark.processes
def test_sigterm_stops_a_real_trainer_with_exit_143(tmp_path, trained3):
    run = tmp_path / "run"
    args = [*SMOKE, "--run-dir", str(run), "run.iterations=50"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "drat_cli", "train", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    latest = run / "checkpoints" / "latest.pt"
    deadline = time.monotonic() + 120
    while not latest.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    text = one_line(err)
    assert "interrupted (SIGTERM) at iteration" in text and "--resume" in text, text
    saved = torch.load(latest, weights_only=True)["iteration"]
    assert f"(iteration {saved})" in text
    out = CliRunner().invoke(main, ["train", "--resume", str(run), "--quiet", "run.iterations=3"])
    if saved >= 2:
        assert "already finished" in out.output
    else:
        assert out.exit_code == 0, out.output
        assert progress_numbers(run) == progress_numbers(trained3)


# -- smaller items ---------------------------------------------------------------------------
def test_eval_of_a_read_only_run_prints_its_results_and_says_what_it_could_not_write(
    cli, trained3, monkeypatch
):
    real = Path.write_text

    def read_only(self, *args, **kwargs):
        if self.name == "eval.json":
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", read_only)
    out = cli("eval", trained3 / "checkpoints" / "latest.pt").output
    text = " ".join(out.split())
    assert "mean ± std" in text and "could not write" in text and "Permission denied" in text


def test_resuming_with_another_bases_checkpoint_says_so_in_one_line(cli, tmp_path, trained3):
    maml = tmp_path / "maml"
    cli("train", "--env", "point-robot", "--method", "maml", "--preset", "smoke", "--quiet",
        "--run-dir", maml)  # fmt: skip
    run = tmp_path / "run"
    shutil.copytree(trained3, run)
    shutil.copy(maml / "checkpoints" / "latest.pt", run / "checkpoints" / "latest.pt")
    out = cli("train", "--resume", run, "run.iterations=5", expect=2).output
    text = one_line(out)
    assert "its base 'maml' (config.yaml: 'pearl')" in text, text
    assert len(text) < 600, text  # not the whole config diff


@pytest.mark.processes
def test_a_sweep_rerun_keeps_the_earlier_log(cli, tmp_path, monkeypatch):
    sweep = tmp_path / "sweep"
    grid = ("--env", "point-robot", "--method", "pearl", "--seeds", "1", "--preset", "smoke")
    monkeypatch.setenv("DRAT_FAULT", "after-checkpoint:0")
    cli("sweep", *grid, "--sweep-dir", sweep, expect=2)
    log = sweep / "point-robot" / "pearl" / "seed0.log"
    first = log.read_text()
    monkeypatch.delenv("DRAT_FAULT")
    cli("sweep", *grid, "--sweep-dir", sweep)
    text = log.read_text()
    assert text.startswith(first) and "started again at" in text[len(first) :]


def test_an_interrupt_just_after_latest_is_renamed_names_it(cli, tmp_path, monkeypatch):
    """A signal that lands after the atomic rename that completes latest.pt, before the loop
    records it, still names the checkpoint on disk (the SIGTERM test's race, made certain)."""
    from drat_cli import train

    real = train.checkpoint.save
    calls = []

    def save_then_interrupt(path, payload):
        real(path, payload)
        if path.name == "latest.pt":
            calls.append(payload["iteration"])
            if len(calls) == 2:
                raise KeyboardInterrupt

    monkeypatch.setattr(train.checkpoint, "save", save_then_interrupt)
    run = tmp_path / "run"
    text = one_line(cli("train", *SMOKE, "--run-dir", run, "run.iterations=5", expect=130).output)
    saved = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)["iteration"]
    assert calls == [0, 1] and saved == 1
    assert "interrupted (SIGINT) at iteration 1" in text and "(iteration 1)" in text, text
