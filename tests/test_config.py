"""Config composition order, struct mode, and the registry files inside the wheel."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import yaml

from drat_cli.compose import compose
from drat_cli.config import ConfigError, registry_names

ROOT = Path(__file__).resolve().parents[1]


def test_layers_apply_in_documented_order(tmp_path):
    base = compose("point-robot", "pearl", "none", "td")
    assert base.base.reward_scale == 100.0  # env YAML's bases.pearl beats registry/bases/pearl.yaml
    assert base.base.meta_batch == 16  # base YAML / plugin default
    assert base.env.n_train_tasks == 80
    preset = compose("point-robot", "pearl", "none", "td", preset="quick")
    assert preset.base.net_size == 64  # preset generic part
    assert preset.base.num_train_steps_per_itr == 400  # preset envs.point-robot part
    f = tmp_path / "mine.yaml"
    f.write_text("base:\n  net_size: 64\n  meta_batch: 8\n")
    filed = compose("point-robot", "pearl", "none", "td", preset="quick", config_file=f)
    assert filed.base.net_size == 64 and filed.base.meta_batch == 8
    over = compose(
        "point-robot",
        "pearl",
        "none",
        "td",
        preset="quick",
        config_file=f,
        overrides=["base.meta_batch=4", "run.seed=9"],
    )
    assert over.base.meta_batch == 4 and over.base.net_size == 64 and over.run.seed == 9


def test_struct_mode_in_files_and_overrides(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("base:\n  netsize: 64\n")
    with pytest.raises(ConfigError, match=r"'base.netsize'.*closest valid key is 'base.net_size'"):
        compose("point-robot", "pearl", "none", "td", config_file=f)
    # the error names the layer that has the bad key or value, not just the key
    with pytest.raises(ConfigError, match=r"'base.netsize' in config file .*bad\.yaml"):
        compose("point-robot", "pearl", "none", "td", preset="smoke", config_file=f)
    with pytest.raises(ConfigError, match=r"'base.net_size' in the command-line overrides"):
        compose("point-robot", "pearl", "none", "td", preset="smoke", overrides=["base.net_size=x"])
    f.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="mapping"):
        compose("point-robot", "pearl", "none", "td", config_file=f)
    f.write_text("base: {net_size: [}")
    with pytest.raises(ConfigError, match="not valid YAML"):
        compose("point-robot", "pearl", "none", "td", config_file=f)
    with pytest.raises(ConfigError, match="plugins with --env"):
        compose("point-robot", "pearl", "none", "td", overrides=["env.name=sparse-point-robot"])


def test_one_merge_of_every_layer_is_the_layer_by_layer_merge(monkeypatch):
    """compose merges its layers in one OmegaConf.merge; merging them one at a time (what
    it falls back to, to name a bad layer) gives the same config, on every family with
    pearl and on a sparse-goal family with a method of each other base."""
    from omegaconf import OmegaConf

    import drat_cli.compose as composition
    from drat_cli.methods import method_base, method_plugins

    seen = []
    one_merge = composition._merge_layers

    def recording(cfg, layers):
        seen.append((cfg, list(layers)))
        return one_merge(cfg, layers)

    monkeypatch.setattr(composition, "_merge_layers", recording)
    for env in registry_names("envs"):
        compose(env, "pearl", "none", "td", preset="smoke", overrides=["run.seed=3"])
    env = "point-robot-goal-params-sparse"
    methods = ("drat", "maml-drat", "mql")
    assert {method_base(m) for m in methods} == {"pearl", "maml", "mql"}
    for method in methods:
        relabel, target = method_plugins(method, env)
        compose(env, method_base(method), relabel, target, preset="quick")
    assert len(seen) == len(registry_names("envs")) + len(methods)
    for schema, layers in seen:
        assert len(layers) >= 4  # env, base, preset (and more): a real sequence
        layered = schema
        for layer, where in layers:
            layered = composition._merge(layered, layer, where)
        assert OmegaConf.to_yaml(one_merge(schema, layers)) == OmegaConf.to_yaml(layered)


def test_presets_exist():
    assert {"paper", "quick", "smoke"} <= set(registry_names("presets"))
    paper = compose("point-robot", "pearl", "none", "td", preset="paper")
    assert paper.run.iterations == 500


@pytest.mark.processes
def test_wheel_ships_registry_yaml(tmp_path):
    # pip builds in the source tree (build/, src/*.egg-info): build a copy of what the wheel
    # is made from, never the repository
    source = tmp_path / "source"
    leftovers = shutil.ignore_patterns("build", "dist", "*.egg-info", "__pycache__")
    for part in ("src", "registry"):
        shutil.copytree(ROOT / part, source / part, ignore=leftovers)
    for part in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / part, source / part)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(source),
        ],
        check=True,
        capture_output=True,
        timeout=240,
    )
    wheel = next(tmp_path.glob("drat_cli-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for rel in (
        "envs/point-robot.yaml",
        "bases/pearl.yaml",
        "presets/quick.yaml",
        "presets/smoke.yaml",
        "presets/paper.yaml",
    ):
        assert f"drat_cli/registry_yaml/{rel}" in names, rel
    entry = [n for n in names if n.endswith("entry_points.txt")][0]
    text = zipfile.ZipFile(wheel).read(entry).decode()
    assert "[drat.envs]" in text and "point-robot = drat_cli.envs.point_robot:PointRobot" in text
    for source in (ROOT / "registry").rglob("*.yaml"):
        yaml.safe_load(source.read_text())  # every registry file parses


def test_a_preset_extends_another_and_circles_are_refused(tmp_path, monkeypatch):
    import drat_cli.compose as composition
    from drat_cli import config

    base = compose("point-robot-goal-params-sparse", "pearl", "air", "td", preset="cpu")
    long = compose("point-robot-goal-params-sparse", "pearl", "air", "td", preset="cpu-long")
    assert base.base.net_size == long.base.net_size == 64  # cpu's generic part
    assert base.base.num_steps_posterior == long.base.num_steps_posterior == 600  # its envs part
    assert (base.run.iterations, long.run.iterations) == (48, 120)  # cpu-long's own layer
    for kind in ("presets",):
        (tmp_path / kind).mkdir()
    (tmp_path / "presets" / "a.yaml").write_text("extends: b\n")
    (tmp_path / "presets" / "b.yaml").write_text("extends: a\n")
    monkeypatch.setattr(config, "registry_root", lambda: tmp_path)
    with pytest.raises(config.ConfigError, match="in a circle: a → b → a"):
        composition.preset_layers("a")


def test_a_preset_section_for_an_unknown_family_is_an_error(tmp_path, monkeypatch):
    """A base's keys put under `envs:` by mistake (as `maml:` once was) must not be ignored."""
    from drat_cli import config

    (tmp_path / "presets").mkdir()
    (tmp_path / "presets" / "p.yaml").write_text("envs:\n  maml:\n    meta_batch: 10\n")
    monkeypatch.setattr(config, "registry_root", lambda: tmp_path)
    with pytest.raises(ConfigError, match=r"envs\.maml` is not a task family"):
        compose("point-robot", "pearl", "none", "td", preset="p")


def test_a_methods_settings_and_a_familys_relabeler_section_refine_the_plugins():
    """drat-paper keeps the paper's AIR and the old windows through its registry file's
    `settings`; the sparse family sets AIR's min_return; air and drat get GH's AIR."""
    from drat_cli.cli import compose_from_options

    sparse = "point-robot-goal-params-sparse"
    sources: list[str] = []
    paper = compose_from_options(
        sparse, None, None, None, "drat-paper", None, None, None, (), sources=sources
    )
    assert (paper.relabel.candidates, paper.relabel.pool_size) == ("per_task", 0)
    assert paper.relabel.min_return is None and paper.relabel.start_value == "v"
    assert paper.transfer.window_starts == "inside"
    assert "registry/methods/drat-paper.yaml (settings.relabelers.air)" in sources
    assert sources.index("registry/envs/point-robot-goal-params-sparse.yaml (relabelers.air)") < (
        sources.index("registry/methods/drat-paper.yaml (settings.relabelers.air)")
    )
    for method in ("air", "drat"):
        cfg = compose_from_options(sparse, None, None, None, method, None, None, None, ())
        assert (cfg.relabel.candidates, cfg.relabel.pool_size, cfg.relabel.min_return) == (
            "all",
            40,
            0.0,
        )
        assert cfg.transfer.window_starts == "steps" and cfg.relabel.start_value == "q"
    dense = compose_from_options("point-robot", None, None, None, "air", None, None, None, ())
    assert dense.relabel.min_return is None
    # an override still wins over the method's settings
    over = compose_from_options(
        sparse, None, None, None, "drat-paper", None, None, None, ("relabel.pool_size=5",)
    )
    assert over.relabel.pool_size == 5
