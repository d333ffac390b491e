"""The example plugin package, installed like a third-party one (pip install into a folder
of its own), is seen by list and train."""

from __future__ import annotations

import ast
import json
import math
import shutil
import sys
from pathlib import Path

import pytest
from conftest import pip_install_into, progress_numbers

from drat_cli import discovery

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
    pip_install_into(source, site)
    return site


@pytest.fixture
def plugin_in_process(plugin_site, monkeypatch):
    """The installed plugin seen by this process, as PYTHONPATH shows it to a new one."""
    monkeypatch.syspath_prepend(str(plugin_site))
    discovery._entry_points.cache_clear()
    yield plugin_site
    monkeypatch.undo()
    discovery._entry_points.cache_clear()
    for name in [m for m in sys.modules if m.split(".")[0] == "drat_example"]:
        del sys.modules[name]


def test_list_sees_the_plugins(cli, plugin_in_process):
    out = cli("list").output
    lines = out.splitlines()
    for name, group in (
        ("example-line", "drat.envs"),
        ("random", "drat.relabelers"),
        ("sac", "drat.bases"),
    ):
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


def test_the_value_target_passes_check_and_trains(cli, plugin_in_process):
    from drat_cli.plugin_checks import check_plugin

    assert check_plugin("drat.targets", "td-lambda").problems == ()
    assert "td-lambda" in cli("check", "td-lambda", "example-line", "random").output


def random_windows(B: int = 6, H: int = 5, seed: int = 0):
    import torch

    from drat_cli.api import TransferWindows

    g = torch.Generator().manual_seed(seed)
    lengths = torch.tensor([5, 3, 1, 5, 4, 2])
    valid = torch.arange(H)[None, :] < lengths[:, None]
    done = torch.zeros(B, H, dtype=torch.bool)
    done[1, 2] = done[4, 3] = True  # two windows end on a terminal step
    r = torch.randn(B, H, generator=g)
    return TransferWindows(
        reward=r,
        done=done,
        valid=valid,
        v=torch.randn(B, H, generator=g),
        q=torch.randn(B, H, generator=g),
        v_next=torch.randn(B, H, generator=g),
        v_target_next=torch.where(valid, torch.randn(B, H, generator=g), float("nan")),
        log_pi=torch.zeros(B, H),
        behaviour_logp=torch.zeros(B, H),
        w_d=torch.ones(B, H),
        source_task=torch.zeros(B, dtype=torch.long),
        target_task=torch.ones(B, dtype=torch.long),
    )


def test_td_lambda_with_lambda_zero_is_td_exactly(plugin_in_process):
    import torch
    from drat_example.td_lambda import TDLambda, TDLambdaConfig
    from omegaconf import OmegaConf

    from drat_cli.targets.td import TDTarget

    w = random_windows()
    zero = TDLambda(OmegaConf.structured(TDLambdaConfig(lam=0.0, horizon=5)))
    td = TDTarget().targets(w, 0.9)
    out = zero.targets(w, 0.9)
    assert torch.equal(out.targets, td.targets) and out.diagnostics == td.diagnostics
    # λ = 1: the window's discounted return bootstrapped at its end (a direct computation)
    one = TDLambda(OmegaConf.structured(TDLambdaConfig(lam=1.0, horizon=5))).targets(w, 0.9)
    row = 1  # 3 valid steps, terminal after the third
    r = w.reward[row]
    expected = torch.tensor([r[0] + 0.9 * r[1] + 0.81 * r[2], r[1] + 0.9 * r[2], r[2], 0, 0])
    assert torch.allclose(one.targets[row], expected)
    row = 0  # 5 valid steps, bootstrapped with V̄ after the last
    tail = w.v_target_next[row, 4]
    assert torch.allclose(
        one.targets[row, 3], w.reward[row, 3] + 0.9 * (w.reward[row, 4] + 0.9 * tail)
    )


def test_td_lambda_zero_over_single_steps_trains_exactly_as_td(cli, plugin_in_process, tmp_path):
    from conftest import progress_numbers

    runs = {}
    for label, target in (
        ("td", ["--target", "td"]),
        ("lam0", ["--target", "td-lambda", "target.lam=0.0", "target.horizon=1"]),
    ):
        runs[label] = tmp_path / label
        cli(
            "train",
            "--env",
            "example-line",
            "--relabel",
            "random",
            *target[:2],
            "--preset",
            "smoke",
            "--quiet",
            "--run-dir",
            runs[label],
            *target[2:],
        )
    assert progress_numbers(runs["td"]) == progress_numbers(runs["lam0"])


def test_the_plugin_ships_its_family_settings_and_preset_section(cli, plugin_in_process):
    import yaml

    out = cli(
        "config",
        "show",
        "--env",
        "example-line",
        "--method",
        "pearl",
        "--preset",
        "quick",
        "--sources",
    ).output
    where = "drat-example 0.1.0: drat_example/drat_registry"
    assert f"#   {where}/envs/example-line.yaml\n" in out
    assert f"#   {where}/envs/example-line.yaml (bases.pearl)\n" in out
    assert f"#   {where}/presets/quick.yaml (envs.example-line.bases.pearl)\n" in out
    cfg = yaml.safe_load(out)
    assert cfg["base"]["reward_scale"] == 10.0  # the family's own settings
    assert cfg["base"]["num_train_steps_per_itr"] == 100  # its quick preset section
    assert cfg["run"]["iterations"] == 10
    plain = yaml.safe_load(
        cli("config", "show", "--env", "example-line", "--method", "pearl").output
    )
    assert plain["base"]["num_train_steps_per_itr"] == 200
    # a built-in family never sees a plugin's preset file
    builtin = yaml.safe_load(
        cli(
            "config", "show", "--env", "point-robot", "--method", "pearl", "--preset", "quick"
        ).output
    )
    assert builtin["base"]["num_train_steps_per_itr"] == 400


def test_a_plugin_preset_file_holds_only_its_own_families():
    from drat_cli.plugin_registry_yaml import check_preset_layer

    with pytest.raises(ValueError) as err:
        check_preset_layer({"base": {"meta_batch": 2}}, "P", ["example-line"])
    assert str(err.value) == (
        "P: a plugin's preset file may hold only `envs:` sections of its own families "
        "(example-line), not `base:`; a preset's generic settings are drat's."
    )
    with pytest.raises(ValueError) as err:
        check_preset_layer({"envs": {"point-robot": {}}}, "P", ["example-line"])
    assert str(err.value) == (
        "P: `envs.point-robot` is not a family of this distribution; a plugin's preset file "
        "may set only its own families (example-line)."
    )


# the skeleton base, on the plugin's family at the smoke preset (the plugin's smoke section
# sizes it), with AIR's relabelling and DRaE's targets
SAC_RUN = (
    "--env",
    "example-line",
    "--base",
    "sac",
    "--relabel",
    "air",
    "--target",
    "drae",
    "--preset",
    "smoke",
    "--quiet",
)


def test_the_skeleton_base_imports_only_the_public_api():
    source = ROOT / "plugins" / "drat-example" / "src" / "drat_example" / "sac.py"
    modules = set()
    for node in ast.walk(ast.parse(source.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            modules.add(node.module)
        elif isinstance(node, ast.Import):
            modules.update(a.name for a in node.names)
    drat = {m for m in modules if m.split(".")[0] == "drat_cli"}
    assert drat == {"drat_cli.plugin"}, drat


def test_the_skeleton_base_passes_check(cli, plugin_in_process):
    from drat_cli.plugin_checks import check_plugin

    result = check_plugin("drat.bases", "sac")
    assert result.problems == () and result.distribution == "drat-example"
    out = cli("check", "sac").output
    assert "sac" in out and "drat.bases" in out and "ok" in out


def test_the_skeleton_base_trains_evaluates_and_resumes_exactly(
    cli, crash, plugin_in_process, tmp_path
):
    straight = tmp_path / "straight"
    cli("train", *SAC_RUN, "--run-dir", straight, "run.iterations=3")
    rows = progress_numbers(straight)
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2]
    for r in rows:  # AIR's D_j reached the critic, weighed by DRaE with a fitted p_ψ
        assert float(r["transfer/trajectories"]) > 0 and float(r["transfer/rows"]) > 0
        assert math.isfinite(float(r["target/rho_l"]))
        assert math.isfinite(float(r["dynamics/heldout_nll_mean"]))
        assert math.isfinite(float(r["loss/qf"])) and math.isfinite(float(r["eval/return_test"]))
    meta = json.loads((straight / "metadata.json").read_text())
    assert meta["plugins"]["base"]["name"] == "sac"
    assert meta["plugins"]["base"]["distribution"] == "drat-example"

    ckpt = straight / "checkpoints" / "latest.pt"
    cli("eval", ckpt, "--seed", 5, "--episodes", 2)
    first = json.loads((ckpt.parent / "eval.json").read_text())
    assert first["iteration"] == 2 and len(first["per_task"]) == 4  # the smoke test tasks
    assert math.isfinite(first["mean"])
    cli("eval", ckpt, "--seed", 5, "--episodes", 2)
    assert json.loads((ckpt.parent / "eval.json").read_text())["per_task"] == first["per_task"]

    # killed in iteration 1 before its checkpoint: resumed from iteration 0's, it gives the
    # uninterrupted run's numbers (timing columns aside)
    killed = tmp_path / "killed"
    crash("before-checkpoint", 1, "train", *SAC_RUN, "--run-dir", killed, "run.iterations=3")
    assert len(progress_numbers(killed)) == 2
    cli("train", "--resume", killed, "--quiet")
    assert progress_numbers(killed) == rows
