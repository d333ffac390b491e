"""Entry-point discovery: unknown names, broken plugins, duplicate names, drat list."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from drat_cli import config, discovery


def install_fake_dist(folder, monkeypatch, name: str, entry_points: str) -> None:
    """A distribution on sys.path made of a dist-info folder only."""
    info = folder / f"{name}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(entry_points)
    monkeypatch.syspath_prepend(str(folder))
    discovery._entry_points.cache_clear()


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
    discovery._entry_points.cache_clear()


@pytest.fixture
def rival_dist(tmp_path, monkeypatch):
    install_fake_dist(
        tmp_path / "site_rival",
        monkeypatch,
        "rivalplug",
        "[drat.relabelers]\nnone = drat_cli.relabel.none:NoRelabel\n",
    )
    yield
    discovery._entry_points.cache_clear()


def test_builtins_are_discovered_through_entry_points():
    for group, name in (
        ("envs", "point-robot"),
        ("backends", "analytic"),
        ("bases", "pearl"),
        ("relabelers", "none"),
        ("targets", "td"),
    ):
        cls = discovery.load(group, name)
        assert cls.name == name
        assert discovery.entry_point(group, name).dist.name == "drat-cli"


def test_unknown_name_names_valid_ones_and_closest():
    with pytest.raises(discovery.PluginError) as err:
        discovery.load("envs", "pointrobot")
    msg = str(err.value)
    assert "'pointrobot'" in msg and "did you mean 'point-robot'" in msg
    assert "sparse-point-robot" in msg
    with pytest.raises(discovery.PluginError, match="unknown plugin group 'env'.*'envs'"):
        discovery.names("env")


def test_broken_plugin_is_reported_and_does_not_break_others(broken_dist, cli, tmp_path):
    with pytest.raises(discovery.PluginError) as err:
        discovery.load("envs", "broken-env")
    msg = str(err.value)
    assert "broken-env" in msg and "fakeplug 1.0" in msg and "boom: needs libfoo" in msg
    rows = {(r.group, r.name): r for r in discovery.list_plugins()}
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


@pytest.fixture
def second_rival_dist(tmp_path, monkeypatch):
    """A second third-party distribution registering a name the first one registers."""
    for name in ("rivalplug", "otherplug"):
        install_fake_dist(
            tmp_path / f"site_{name}",
            monkeypatch,
            name,
            "[drat.relabelers]\ntwin = drat_cli.relabel.none:NoRelabel\n",
        )
    yield
    discovery._entry_points.cache_clear()


def test_a_plugin_never_takes_a_builtins_name(rival_dist, cli, tmp_path):
    # the plain name stays the built-in's
    ep = discovery.entry_point("relabelers", "none")
    assert ep.dist.name == "drat-cli"
    # the plugin's entry is chosen as DISTRIBUTION:NAME
    assert discovery.entry_point("relabelers", "rivalplug:none").dist.name == "rivalplug"
    assert discovery.entry_point("relabelers", "RivalPlug:none").dist.name == "rivalplug"
    rows = {r.name: r for r in discovery.list_plugins("relabelers")}
    assert rows["none"].distribution == "drat-cli" and rows["none"].status == "ok"
    assert rows["rivalplug:none"].status == (
        "shadowed: the built-in 'none' keeps the name; choose this as 'rivalplug:none'"
    )
    with pytest.raises(discovery.PluginError) as err:
        discovery.entry_point("relabelers", "nosuchdist:none")
    assert str(err.value) == (
        "no distribution 'nosuchdist' registers 'none' in drat.relabelers; it is registered "
        "as drat-cli:none, rivalplug:none."
    )
    # the built-in keeps working for everyone in this environment
    cli(
        "train",
        "--env",
        "point-robot",
        "--method",
        "pearl",
        "--preset",
        "smoke",
        "--quiet",
        "--run-dir",
        tmp_path / "builtin",
    )
    # and the plugin runs when chosen by its qualified name
    cli(
        "train",
        "--env",
        "point-robot",
        "--relabel",
        "rivalplug:none",
        "--target",
        "td",
        "--preset",
        "smoke",
        "--quiet",
        "--run-dir",
        tmp_path / "plugin",
    )
    meta = json.loads((tmp_path / "plugin" / "metadata.json").read_text())
    assert meta["plugins"]["relabel"]["distribution"] == "rivalplug"
    assert meta["plugins"]["relabel"]["name"] == "rivalplug:none"


def test_two_third_party_plugins_with_one_name_are_an_error(second_rival_dist, cli, tmp_path):
    with pytest.raises(discovery.PluginError) as err:
        discovery.load("relabelers", "twin")
    msg = str(err.value)
    assert msg == (
        "the name 'twin' in drat.relabelers is registered twice, by otherplug 1.0 "
        "(drat_cli.relabel.none:NoRelabel) and rivalplug 1.0 (drat_cli.relabel.none:NoRelabel); "
        "choose one as 'otherplug:twin' or 'rivalplug:twin', or uninstall one of these "
        "distributions."
    )
    statuses = {r.name: r.status for r in discovery.list_plugins("relabelers")}
    assert statuses["rivalplug:twin"] == (
        "error: name also registered by otherplug; choose this as 'rivalplug:twin'"
    )
    out = cli(
        "train",
        "--env",
        "point-robot",
        "--relabel",
        "twin",
        "--target",
        "td",
        "--preset",
        "smoke",
        "--run-dir",
        tmp_path / "r",
        expect=2,
    ).output
    assert "registered twice" in out and not (tmp_path / "r").exists()
    assert discovery.entry_point("relabelers", "otherplug:twin").dist.name == "otherplug"


@pytest.fixture
def stray_dist(tmp_path, monkeypatch):
    install_fake_dist(
        tmp_path / "site_stray",
        monkeypatch,
        "strayplug",
        "[drat.relabeler]\nmyrel = drat_cli.relabel.none:NoRelabel\n",
    )
    discovery.clear_cache()
    yield
    discovery.clear_cache()


def test_entry_points_in_a_misspelt_group_are_warned_about(stray_dist, cli, tmp_path):
    warning = (
        "strayplug 1.0 registers 'myrel' in the entry-point group 'drat.relabeler', which "
        "drat does not read (did you mean 'drat.relabelers'?); drat's groups are drat.envs, "
        "drat.backends, drat.bases, drat.relabelers, drat.targets."
    )
    assert [s.warning() for s in discovery.stray_entry_points()] == [warning]
    out = cli("list").output
    assert "warning: " + warning in " ".join(out.split())
    with pytest.raises(discovery.PluginError) as err:
        discovery.load("relabelers", "myrel")
    assert str(err.value).endswith(
        "(strayplug 1.0 registers 'myrel' in the group 'drat.relabeler', which drat does not "
        "read; it belongs in 'drat.relabelers')"
    )


def test_list_table_columns(cli):
    out = cli("list", "bases").output
    for col in ("name", "group", "distribution", "version", "status"):
        assert col in out
    assert "pearl" in out and "drat-cli" in out and "ok" in out
    assert "unknown plugin group" in cli("list", "nope", expect=2).output


def test_list_methods_shows_what_each_method_chooses(cli):
    rows = {}
    for line in cli("list", "methods").output.splitlines():
        cells = [c.strip() for c in line.split("│")[1:-1]]
        if len(cells) == 5 and cells[0] not in ("", "method"):
            rows[cells[0]] = tuple(cells[1:])
    assert sorted(rows) == config.registry_names("methods")
    assert rows["drat"] == ("pearl", "air", "return", "dr2")
    assert rows["maml-drat"] == ("maml", "air", "return", "drae")
    assert rows["mql"] == ("mql", "none", "none", "td")
    out = " ".join(cli("list", "method", expect=2).output.split())
    assert "unknown plugin group 'method'" in out and "`drat list methods`" in out


def test_loading_is_lazy():
    code = (
        "import sys; from drat_cli import discovery; discovery.load('envs', 'point-robot');"
        "print(any(m.startswith(('mujoco', 'dm_control', 'drat_cli.bases')) "
        "for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_listing_and_a_sweep_driver_never_import_torch():
    """torch takes seconds to import: `drat list` and a sweep's driver (which its Ray
    workers import too) do without it, and an error still becomes the one-paragraph exit 2."""
    code = (
        "import sys; from drat_cli.cli import main; import drat_cli.sweep\n"
        "for args in (['list', 'envs'], ['list', 'methods'], ['list', 'bogus']):\n"
        "    try: main(args, standalone_mode=False)\n"
        "    except Exception as exc: print(type(exc).__name__)\n"
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-2:] == ["UserError", "False"], out.stdout + out.stderr
