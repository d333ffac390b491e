"""Shared helpers: run the CLI in-process, crash a run in-process, read run directories."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from drat_cli.cli import main
from drat_cli.logging import TIMING_PREFIX
from drat_cli.run_env import NO_PLOTS_ENV


def pytest_configure(config):
    if hasattr(config, "workerinput"):  # a pytest-xdist worker: `make test` runs one per core
        import torch

        torch.set_num_threads(1)  # as training does (run.threads): no threads fighting for cores


def pytest_collection_modifyitems(items):
    """Tests that start drat processes take longest: they run first, so that no pytest-xdist
    worker is left with one of them at the end (the rest keep their order)."""
    items.sort(key=lambda item: item.get_closest_marker("processes") is None)


@pytest.fixture(autouse=True)
def _fresh_notices():
    """drat's one-line notices print once per process; each test starts with none said."""
    from drat_cli import config

    config._NOTICED.clear()


@pytest.fixture(autouse=True)
def _no_run_plots(request, monkeypatch):
    """Drawing a run's PNGs takes longer than a whole smoke run of point-robot; tests
    that do not look at them (all but those marked `plots`) skip drawing, in this process
    and in the drat processes they start. `drat plot` still draws."""
    if request.node.get_closest_marker("plots") is None:
        monkeypatch.setenv(NO_PLOTS_ENV, "1")
    else:
        monkeypatch.delenv(NO_PLOTS_ENV, raising=False)


@pytest.fixture
def cli():
    runner = CliRunner()

    def run(*args: str, expect: int | None = 0):
        result = runner.invoke(main, [str(a) for a in args], catch_exceptions=False)
        if expect is not None:
            assert result.exit_code == expect, result.output
        return result

    return run


@pytest.fixture
def crash(monkeypatch):
    """`crash(point, K, *args)`: run `drat *args` in-process and crash it at the fault point
    `point` of iteration K (drat_cli.train.inject_fault), as a kill of the process would."""

    from drat_cli.train import FAULT_ENV, SimulatedCrash  # torch: not in pytest-xdist's controller

    def run(point: str, iteration: int, *args: str) -> None:
        with monkeypatch.context() as m:
            m.setenv(FAULT_ENV, f"raise:{point}:{iteration}")
            with pytest.raises(SimulatedCrash):
                CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)

    return run


def progress_numbers(run_dir: Path) -> list[dict[str, str]]:
    """progress.csv rows without the timing columns (which may differ between runs)."""
    with (Path(run_dir) / "progress.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{k: v for k, v in r.items() if not k.startswith(TIMING_PREFIX)} for r in rows]


# Recorded fixtures (tests/fixtures/golden, tests/fixtures/device) were written on a CPU whose
# torch kernels may differ from this one's (AVX-512 against AVX2 gemm paths: float32 sums
# in another order). A number then differs in its last digits: on an AMD EPYC with AVX2 the
# largest relative difference over every fixture was 5.3e-5 (`loss/qf` after 3 iterations;
# values within 1e-6 of each other aside, such as a loss of about 1e-8), see
# tests/fixtures/golden/README.md. The tolerance is 20 times that; a change of the
# algorithm moves numbers by far more. Non-numbers and integer columns (step counts) must
# match exactly; on the recording CPU every number matches exactly.
RECORDED_REL_TOL = 1e-3
RECORDED_ABS_TOL = 1e-6


def _same_recorded_value(got: str | None, want: str) -> bool:
    if got == want:
        return True
    if got is None:
        return False
    try:
        a, b = float(got), float(want)
    except ValueError:
        return False
    if b.is_integer() and "." not in want and "e" not in want.lower():
        return False  # an integer column (steps, counts): exact
    return abs(a - b) <= max(RECORDED_REL_TOL * max(abs(a), abs(b)), RECORDED_ABS_TOL)


def assert_matches_recorded(got: list[dict[str, str]], recorded: list[dict[str, str]]) -> None:
    """Every recorded column of every row equals the run's: exactly, or for a float within
    the cross-CPU round-off above (the differences are listed when a row fails)."""
    assert len(got) == len(recorded), (len(got), len(recorded))
    for i, (row, want) in enumerate(zip(got, recorded, strict=True)):
        assert set(want) <= set(row), sorted(set(want) - set(row))
        bad = {
            k: (row.get(k), v) for k, v in want.items() if not _same_recorded_value(row.get(k), v)
        }
        assert not bad, f"row {i}: (got, recorded) {bad}"


def pip_install_into(source: Path, site: Path) -> None:
    """Install the package at `source` into the folder `site` (no dependencies, no build
    isolation: the test environment already has setuptools), as a user's pip would."""
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(site),
            str(source),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )


def add_env_plugin(monkeypatch, folder: Path, name: str, module: str, source: str) -> None:
    """Register `module.py` (written from `source` into `folder`) as the family `name` in
    drat.envs, beside the installed plugins, for this test only."""
    from importlib.metadata import EntryPoint

    from drat_cli import discovery

    (folder / f"{module}.py").write_text(source)
    monkeypatch.syspath_prepend(str(folder))
    real = discovery._entry_points

    def with_plugin(group):
        found = dict(real(group))
        if group == "drat.envs":
            found[name] = (EntryPoint(name, f"{module}:Family", group),)
        return found

    monkeypatch.setattr(discovery, "_entry_points", with_plugin)
