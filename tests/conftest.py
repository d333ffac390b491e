"""Shared helpers: run the CLI in-process and read run directories."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from click.testing import CliRunner

from drat_cli.cli import main
from drat_cli.logging import TIMING_PREFIX


@pytest.fixture
def cli():
    runner = CliRunner()

    def run(*args: str, expect: int | None = 0):
        result = runner.invoke(main, [str(a) for a in args], catch_exceptions=False)
        if expect is not None:
            assert result.exit_code == expect, result.output
        return result

    return run


def progress_numbers(run_dir: Path) -> list[dict[str, str]]:
    """progress.csv rows without the timing columns (which may differ between runs)."""
    with (Path(run_dir) / "progress.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{k: v for k, v in r.items() if not k.startswith(TIMING_PREFIX)} for r in rows]
