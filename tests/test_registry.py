"""Entry-point discovery: unknown names, broken plugins, duplicate names, drat list."""

from __future__ import annotations

import pytest

from drat_cli import registry


def install_fake_dist(folder, monkeypatch, name: str, entry_points: str) -> None:
    """A distribution on sys.path made of a dist-info folder only."""
    info = folder / f"{name}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(entry_points)
    monkeypatch.syspath_prepend(str(folder))
    registry._entry_points.cache_clear()


@pytest.fixture
def broken_dist(tmp_path, monkeypatch):
    folder = tmp_path / "site_broken"
    install_fake_dist(
        folder,
        monkeypatch,
        "fakeplug",
        "[drat.envs]\nbroken-env = fakeplug_broken:Thing\n"
        "fine-env = drat_cli.envs.point_robot:PointRobot\n",
    )
    (folder / "fakeplug_broken.py").write_text("raise ImportError('boom: needs libfoo')\n")
    yield
    registry._entry_points.cache_clear()


@pytest.fixture
def rival_dist(tmp_path, monkeypatch):
    install_fake_dist(
        tmp_path / "site_rival",
        monkeypatch,
        "rivalplug",
        "[drat.relabelers]\nnone = drat_cli.relabel.none:NoRelabel\n",
    )
    yield
    registry._entry_points.cache_clear()


def test_builtins_are_discovered_through_entry_points():
    for group, name in (
        ("envs", "point-robot"),
        ("backends", "analytic"),
        ("bases", "pearl"),
        ("relabelers", "none"),
        ("targets", "td"),
    ):
        cls = registry.load(group, name)
        assert cls.name == name
        assert registry.entry_point(group, name).dist.name == "drat-cli"


def test_unknown_name_names_valid_ones_and_closest():
    with pytest.raises(registry.PluginError) as err:
        registry.load("envs", "pointrobot")
    msg = str(err.value)
    assert "'pointrobot'" in msg and "did you mean 'point-robot'" in msg
    assert "sparse-point-robot" in msg
    with pytest.raises(registry.PluginError, match="unknown plugin group 'env'.*'envs'"):
        registry.names("env")


def test_broken_plugin_is_reported_and_does_not_break_others(broken_dist, cli, tmp_path):
    with pytest.raises(registry.PluginError) as err:
        registry.load("envs", "broken-env")
    msg = str(err.value)
    assert "broken-env" in msg and "fakeplug 1.0" in msg and "boom: needs libfoo" in msg
    rows = {(r.group, r.name): r for r in registry.list_plugins()}
    assert rows[("drat.envs", "broken-env")].status.startswith("error: ImportError")
    assert rows[("drat.envs", "fine-env")].status == "ok"
    assert rows[("drat.envs", "point-robot")].status == "ok"
    out = cli("list", "envs").output
    assert "broken-env" in out and "fakeplug" in out
    out = cli(
        "train", "--env", "broken-env", "--preset", "smoke", "--run-dir", tmp_path / "r", expect=2
    ).output
    assert "broken-env" in out and "boom" in out and "Traceback" not in out
    cli("train", "--env", "fine-env", "--preset", "smoke", "--quiet", "--run-dir", tmp_path / "ok")


def test_duplicate_name_is_an_error_naming_both(rival_dist, cli, tmp_path):
    with pytest.raises(registry.PluginError) as err:
        registry.load("relabelers", "none")
    msg = str(err.value)
    assert "registered twice" in msg and "drat-cli" in msg and "rivalplug" in msg
    statuses = [r.status for r in registry.list_plugins("relabelers") if r.name == "none"]
    assert len(statuses) == 2 and all("also registered" in s for s in statuses)
    out = cli(
        "train",
        "--env",
        "point-robot",
        "--method",
        "pearl",
        "--preset",
        "smoke",
        "--run-dir",
        tmp_path / "r",
        expect=2,
    ).output
    assert "registered twice" in out


def test_list_table_columns(cli):
    out = cli("list", "bases").output
    for col in ("name", "group", "distribution", "version", "status"):
        assert col in out
    assert "pearl" in out and "drat-cli" in out and "ok" in out
    assert "unknown plugin group" in cli("list", "nope", expect=2).output


def test_loading_is_lazy():
    import subprocess
    import sys

    code = (
        "import sys; from drat_cli import registry; registry.load('envs', 'point-robot');"
        "print(any(m.startswith(('mujoco', 'dm_control', 'drat_cli.bases')) "
        "for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
