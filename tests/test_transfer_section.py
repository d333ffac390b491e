"""The `transfer:` section: the sample transfer's settings in one place for every base, and
configs of an older drat (their transfer settings under `base:`) read as today's."""

from __future__ import annotations

import shutil
from dataclasses import fields
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from drat_cli import rundir
from drat_cli.compose import compose
from drat_cli.config import move_transfer_keys, transfer_node
from drat_cli.plugin_checks import class_problems
from drat_cli.transfer import TransferSettings

OLD_RUN = Path(__file__).parent / "fixtures" / "checkpoint_f42454a"  # written by f42454a
MOVED = {
    "transfer_batch_size": "batch_size",
    "dynamics_hidden": "dynamics_hidden",
    "dynamics_train_steps": "dynamics_train_steps",
    "dynamics_batch_size": "dynamics_batch_size",
    "dynamics_shared": "dynamics_shared",
    "dynamics_eval_every": "dynamics_eval_every",
    "dynamics_patience": "dynamics_patience",
}


def notes(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("note: ")]


def old_base_section() -> dict:
    return yaml.safe_load((OLD_RUN / "config.yaml").read_text())["base"]


def test_no_base_config_declares_a_transfer_key():
    from drat_cli.bases.maml.base import MamlConfig
    from drat_cli.bases.mql.base import MqlConfig
    from drat_cli.bases.pearl.base import PearlConfig

    transfer = set(TransferSettings.BASE_KEYS) | {f.name for f in fields(TransferSettings)}
    for config in (PearlConfig, MamlConfig, MqlConfig):
        own = {f.name for f in fields(config)} - {"batch_size"}  # PEARL's RL batch, its own
        assert own.isdisjoint(transfer), (config.__name__, own & transfer)


def test_an_old_run_config_is_read_with_its_transfer_settings_in_the_transfer_section(
    tmp_path, capsys
):
    run = tmp_path / "old"
    shutil.copytree(OLD_RUN, run)
    cfg = rundir.load_run_config(run)
    old = old_base_section()
    for key, new in MOVED.items():
        assert key not in cfg.base
        assert OmegaConf.to_container(cfg.transfer)[new] == old[key]  # type: ignore[index]
    assert cfg.transfer.batch_size == 8 and list(cfg.transfer.dynamics_hidden) == [32, 32]
    assert cfg.base.transfer_losses == "all"  # PEARL's own key stays its
    (line,) = notes(capsys.readouterr().err)
    assert str(run / "config.yaml") in line
    assert "base.transfer_batch_size → transfer.batch_size" in line
    assert "base.dynamics_hidden → transfer.dynamics_hidden" in line


def test_an_old_checkpoints_embedded_config_is_migrated_alike():
    _, cfg = rundir.load_checkpoint(OLD_RUN / "checkpoints" / "latest.pt", quiet=True)
    old = old_base_section()
    assert {new: cfg.transfer[new] for new in MOVED.values()} == {
        new: old[key] for key, new in MOVED.items()
    }


def test_resuming_an_old_run_says_so_once(cli, tmp_path):
    run = tmp_path / "old"
    shutil.copytree(OLD_RUN, run)
    out = cli("train", "--resume", run, "--quiet", "run.iterations=3").output
    assert len(notes(out)) == 1, out  # config.yaml's; the checkpoint's own config is quiet
    rewritten = yaml.safe_load((run / "config.yaml").read_text())  # the override rewrote it
    assert rewritten["transfer"]["batch_size"] == 8 and "dynamics_hidden" not in rewritten["base"]


def test_old_override_keys_are_moved_with_a_notice(capsys):
    cfg = compose(
        "point-robot",
        "pearl",
        "air",
        "dr2",
        preset="smoke",
        overrides=["base.transfer_batch_size=5", "base.transfer_window_starts=inside"],
    )
    assert (cfg.transfer.batch_size, cfg.transfer.window_starts) == (5, "inside")
    (line,) = notes(capsys.readouterr().err)
    assert line.startswith("note: the command-line overrides: ")
    assert "base.transfer_window_starts → transfer.window_starts" in line
    today = ["transfer.batch_size=5", "transfer.window_starts=inside"]
    new = compose("point-robot", "pearl", "air", "dr2", preset="smoke", overrides=today)
    assert new.transfer == cfg.transfer and notes(capsys.readouterr().err) == []


def test_a_key_the_bases_own_config_declares_is_not_moved():
    layer = {"base": {"dynamics_hidden": [4], "transfer_batch_size": 3}}
    moves = move_transfer_keys(layer, base_keys={"dynamics_hidden"})
    assert moves == [("base.transfer_batch_size", "transfer.batch_size")]
    assert layer == {"base": {"dynamics_hidden": [4]}, "transfer": {"batch_size": 3}}


def test_presets_and_methods_give_each_base_its_own_transfer_settings():
    env = "point-robot-goal-params-sparse"
    for base in ("pearl", "maml"):
        cfg = compose(env, base, "air", "drae", preset="cpu")
        assert (cfg.transfer.batch_size, list(cfg.transfer.dynamics_hidden)) == (32, [64, 64])
        assert cfg.transfer.dynamics_train_steps == 50
    assert compose(env, "mql", "none", "td", preset="cpu").transfer.batch_size == 64
    # drat-paper keeps the windows that fit inside on pearl only (settings.bases.pearl)
    pearl = compose(env, "pearl", "air", "drae", method="drat-paper")
    maml = compose(env, "maml", "air", "drae", method="drat-paper")
    assert (pearl.transfer.window_starts, maml.transfer.window_starts) == ("inside", "steps")


def test_a_base_declares_its_own_transfer_defaults_and_drat_check_names_bad_ones():
    class Small:
        transfer_defaults = {"batch_size": 16, "dynamics_hidden": [8]}

    node = transfer_node(Small)
    assert (node.batch_size, list(node.dynamics_hidden), node.dynamics_train_steps) == (
        16,
        [8],
        100,
    )

    class Typo:
        transfer_defaults = {"transfer_batch_size": 16}

    assert any("transfer_batch_size" in p for p in class_problems("drat.bases", Typo))


def test_settings_read_a_plugin_section_by_the_old_names():
    legacy = OmegaConf.create({"name": "sac", "transfer_batch_size": 7, "dynamics_shared": True})
    got = TransferSettings.from_config(legacy)
    assert (got.batch_size, got.dynamics_shared, got.dynamics_hidden) == (7, True, [128, 128])
    assert TransferSettings.from_config(OmegaConf.structured(TransferSettings)) == (
        TransferSettings()
    )


@pytest.mark.parametrize("key", sorted(TransferSettings.RANGES))
def test_every_transfer_key_has_a_field(key):
    assert key in {f.name for f in fields(TransferSettings)}


def test_a_notice_is_said_once_per_process(capsys):
    """drat estimate reads a checkpoint's embedded config twice; its notice prints once."""
    from drat_cli.config import notice

    notice("the same thing")
    notice("the same thing")
    notice("another thing")
    assert capsys.readouterr().err == "note: the same thing\nnote: another thing\n"
