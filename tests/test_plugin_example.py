"""The example plugin package, installed like a third-party one, is seen by list and train."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    site = tmp_path_factory.mktemp("site")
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
            str(ROOT / "plugins" / "drat-example"),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    return site


def drat(site: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(site), "COLUMNS": "200"}
    return subprocess.run(
        [sys.executable, "-m", "drat_cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


def test_list_sees_the_plugins(plugin_site):
    out = drat(plugin_site, "list")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    for name, group in (("example-line", "drat.envs"), ("random", "drat.relabelers")):
        row = [ln for ln in lines if f" {name} " in ln]
        assert row, out.stdout
        assert group in row[0] and "drat-example" in row[0] and "0.1.0" in row[0]
        assert "ok" in row[0]


def test_train_uses_the_plugin_family_and_relabeler(plugin_site, tmp_path):
    run = tmp_path / "run"
    out = drat(
        plugin_site,
        "train",
        "--env",
        "example-line",
        "--relabel",
        "random",
        "--target",
        "td",
        "--preset",
        "smoke",
        "--quiet",
        "--run-dir",
        str(run),
    )
    assert out.returncode == 0, out.stderr + out.stdout
    text = (run / "progress.csv").read_text()
    header = text.splitlines()[0].split(",")
    last = dict(zip(header, text.splitlines()[-1].split(","), strict=True))
    assert float(last["transfer/trajectories"]) > 0  # the relabeler's batch reached the base
    meta = (run / "metadata.json").read_text()
    assert "drat-example" in meta
    out = drat(plugin_site, "envs", "show", "example-line")
    assert "-|s' - g|" in out.stdout
