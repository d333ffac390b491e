"""The example plugin package, installed like a third-party one (pip install into a folder
of its own), is seen by list and train."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from drat_cli import registry

ROOT = Path(__file__).resolve().parents[1]

# one install per worker under pytest-xdist: the tests of this file run in one worker
pytestmark = pytest.mark.xdist_group("drat-example")


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    # pip builds in the source tree (build/, *.egg-info): build a copy, never the repository
    source = tmp_path_factory.mktemp("src") / "drat-example"
    shutil.copytree(
        ROOT / "plugins" / "drat-example",
        source,
        ignore=shutil.ignore_patterns("build", "dist", "*.egg-info", "__pycache__"),
    )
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
            str(source),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    return site


@pytest.fixture
def plugin_in_process(plugin_site, monkeypatch):
    """The installed plugin seen by this process, as PYTHONPATH shows it to a new one."""
    monkeypatch.syspath_prepend(str(plugin_site))
    registry._entry_points.cache_clear()
    yield plugin_site
    monkeypatch.undo()
    registry._entry_points.cache_clear()
    for name in [m for m in sys.modules if m.split(".")[0] == "drat_example"]:
        del sys.modules[name]


def test_list_sees_the_plugins(cli, plugin_in_process):
    out = cli("list").output
    lines = out.splitlines()
    for name, group in (("example-line", "drat.envs"), ("random", "drat.relabelers")):
        row = [ln for ln in lines if f" {name} " in ln]
        assert row, out
        assert group in row[0] and "drat-example" in row[0] and "0.1.0" in row[0]
        assert "ok" in row[0]


def test_train_uses_the_plugin_family_and_relabeler(cli, plugin_in_process, tmp_path):
    run = tmp_path / "run"
    cli(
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
        run,
    )
    text = (run / "progress.csv").read_text()
    header = text.splitlines()[0].split(",")
    last = dict(zip(header, text.splitlines()[-1].split(","), strict=True))
    assert float(last["transfer/trajectories"]) > 0  # the relabeler's batch reached the base
    meta = (run / "metadata.json").read_text()
    assert "drat-example" in meta
    out = cli("envs", "show", "example-line").output
    assert "-|s' - g|" in out
