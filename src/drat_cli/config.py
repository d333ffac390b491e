"""The run config's vocabulary and its YAML files: what every config module builds on.

- `ConfigError`, the error of a config that cannot be composed;
- `SECTIONS` (run, env, base, relabel, target, transfer), the plugin group of each plugin
  section (`PLUGIN_GROUP_OF`), `RunConfig`, the keys under `run:`, a plugin's section as
  its `Config` dataclass gives it (`_schema_node`: composition and `drat check` build from
  it) and the `transfer:` section with a base's own defaults (`transfer_node`);
- what older configs still say: retired keys (`RETIRED_KEYS`) and the transfer settings
  that were `base:` keys (`move_transfer_keys`), with the one-line `notice` a move prints;
- reading YAML: drat's registry (`registry/` in the repository, shipped as the package
  data of `drat_cli.registry_yaml`), a plugin's own registry files (`drat_registry/` in its
  distribution, `drat_cli.plugin_registry_yaml`) and user files (`--config FILE`), each parsed
  once per process and checked to be a mapping of config sections;
- `to_yaml`, a resolved config as the text config.yaml and checkpoints hold.

How a run config is composed from these is `drat_cli.compose`; the `RANGES` its values are
checked against, `drat_cli.ranges`; `--method` and registry/methods/, `drat_cli.methods`.
"""

from __future__ import annotations

import copy
import functools
import sys
from collections.abc import Mapping
from dataclasses import dataclass, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import yaml
from omegaconf import DictConfig, OmegaConf

from drat_cli import discovery
from drat_cli.api import Base, optional_member
from drat_cli.transfer.settings import TransferSettings

# `transfer:`: the sample transfer's own settings (drat_cli.transfer.settings), no plugin's
SECTIONS = ("run", "env", "base", "relabel", "target", "transfer")
PLUGIN_GROUP_OF = {"env": "envs", "base": "bases", "relabel": "relabelers", "target": "targets"}


class ConfigError(Exception):
    """A config that cannot be composed; the message names the bad value and valid ones."""


@dataclass
class RunConfig:
    """Keys under `run:`: what the trainer does around the algorithm."""

    seed: int = 0
    method: str = ""  # the paper's method name this run is (registry/methods), for plots
    iterations: int = 500
    eval_every: int = 1
    checkpoint_every: int = 10  # keep checkpoints/iter_NNNNNN.pt every K iterations
    threads: int = 2  # torch CPU threads (and XLA's, for the mjx backend)
    # where every base's networks and batches, p_ψ and the value targets run: auto (cuda
    # when torch sees one), cpu, cuda; cpu by default, because determinism is promised on
    # CPU only
    device: str = "cpu"
    tensorboard: bool = False
    # every K iterations, a cheap check of the values against the simulator's truth where
    # the family's state can be set: Monte-Carlo rollouts of π under task j from a few
    # transferred start states (diag/true_*, drat_cli.truth_check); 0: never
    diagnose_every: int = 0

    RANGES: ClassVar[dict[str, str]] = {
        "seed": "[0, 4294967296)",  # numpy's and torch's seeds are 32-bit
        "diagnose_every": ">= 0",
        "iterations": ">= 1",
        "eval_every": ">= 1",
        "checkpoint_every": ">= 0",  # 0: no iter_NNNNNN.pt snapshots
        "threads": ">= 1",
        "device": "{auto, cpu, cuda}",
    }


def _schema_node(cls: type, name: str) -> DictConfig:
    config_cls = getattr(cls, "Config", None)
    if config_cls is None or not is_dataclass(config_cls):
        raise ConfigError(
            f"plugin {name!r} ({cls.__module__}.{cls.__qualname__}) has no Config dataclass."
        )
    node = OmegaConf.structured(config_cls)
    if "name" in [f.name for f in fields(config_cls)]:
        node.name = name
    return node


def transfer_node(base_cls: type) -> DictConfig:
    """The `transfer:` section's schema on the base `base_cls`: TransferSettings, under the
    base's own `transfer_defaults` (drat_cli.api.Base; `drat check` checks their keys)."""
    node = OmegaConf.structured(TransferSettings)
    defaults = optional_member(base_cls, Base, "transfer_defaults")
    merged = OmegaConf.merge(node, dict(defaults or {}))
    assert isinstance(merged, DictConfig)
    return merged


def base_layer(section: Mapping[str, Any]) -> dict[str, Any]:
    """A per-base section (`bases: <base>:` of an env YAML, a preset or a method's
    `settings`) as a config layer: its keys under `base:`, and its `transfer:` mapping, that
    base's transfer settings, as the `transfer:` section."""
    keys = dict(section)
    transfer = keys.pop("transfer", None)
    return {"base": keys} if transfer is None else {"base": keys, "transfer": transfer}


def registry_root():
    return resources.files("drat_cli.registry_yaml")


def registry_names(kind: str) -> list[str]:
    folder = registry_root() / kind
    if not folder.is_dir():
        return []
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def read_registry_yaml(kind: str, name: str) -> dict[str, Any] | None:
    path = registry_root() / kind / f"{name}.yaml"
    if not path.is_file():
        return None
    return _parse_yaml(path.read_text(), f"registry/{kind}/{name}.yaml")


def read_text_file(path: Path, what: str) -> str:
    """The text of a UTF-8 file, or a ConfigError saying why it cannot be read."""
    try:
        return Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{what} {str(path)!r} is not UTF-8 text (byte {exc.start}: "
            f"{exc.object[exc.start : exc.start + 1]!r}); save it as UTF-8 YAML."
        ) from None
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {str(path)!r}: {exc.strerror or exc}.") from None


def _find_cycle(data: Any, path: str, active: set[int]) -> str | None:
    """The dotted path at which `data` contains itself (a self-referencing YAML alias)."""
    if not isinstance(data, (dict, list)):
        return None
    if id(data) in active:
        return path or "(top level)"
    active.add(id(data))
    items = data.items() if isinstance(data, dict) else enumerate(data)
    for key, value in items:
        found = _find_cycle(value, f"{path}.{key}" if path else str(key), active)
        if found:
            return found
    active.discard(id(data))
    return None


def _parse_yaml(text: str, where: str) -> dict[str, Any]:
    """The mapping `text` holds (checked as `_read_yaml` does), a fresh copy each call: a
    registry file is parsed once per process, not once per composed config."""
    return copy.deepcopy(_read_yaml(text, where))


@functools.lru_cache(maxsize=256)
def _read_yaml(text: str, where: str) -> dict[str, Any]:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        # one line: PyYAML's message spans several (the mark's line and column)
        raise ConfigError(f"{where} is not valid YAML: {' '.join(str(exc).split())}") from exc
    except RecursionError:
        raise ConfigError(f"{where} is nested too deeply to be a drat config.") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{where} must hold a mapping of config sections, not {type(data).__name__}."
        )
    cycle = _find_cycle(data, "", set())
    if cycle:
        raise ConfigError(
            f"{where} refers to itself through a YAML alias at {cycle!r}; a config must be a "
            "tree of plain values (anchors and aliases may repeat a value, not contain it)."
        )
    for section, value in data.items():
        if section in SECTIONS and value is not None and not isinstance(value, dict):
            raise ConfigError(
                f"{where}: `{section}` must be a mapping of keys (such as "
                f"`{section}: {{key: value}}`), not the {type(value).__name__} {value!r}."
            )
    return data


def _split_section(data: dict[str, Any], key: str, where: str) -> tuple[dict, dict]:
    data = dict(data)
    special = data.pop(key, None) or {}
    if not isinstance(special, dict):
        raise ConfigError(f"{where}: `{key}` must be a mapping.")
    return data, special


def plugin_yaml(kind: str, name: str) -> tuple[str, dict[str, Any] | None]:
    """(where, data) of the registry YAML of the plugin `name` of `kind` (envs, bases,
    relabelers, targets): drat's file for a built-in, the plugin's own for a plugin."""
    from drat_cli import plugin_registry_yaml

    group = "drat." + kind
    if plugin_registry_yaml.is_plugin(group, name):
        found = plugin_registry_yaml.plugin_file(kind, group, name)
        if found is None:
            return f"{kind}/{name}.yaml", None
        return found[0], _parse_yaml(found[1], found[0])
    return f"registry/{kind}/{name}.yaml", read_registry_yaml(kind, name)


def plugin_preset_envs(preset: str, env: str) -> tuple[str, dict[str, Any]] | None:
    """(where, section) of the plugin family `env`'s own settings for the preset layer
    `preset`, from its distribution's preset file; None when it has none."""
    from drat_cli import plugin_registry_yaml

    found = plugin_registry_yaml.preset_section(preset, env)
    if found is None:
        return None
    where, text, plain = found
    try:
        envs = plugin_registry_yaml.check_preset_layer(
            _parse_yaml(text, where), where, plugin_registry_yaml.own_families(env)
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    section = envs.get(plain)
    return None if section is None else (where, section)


def read_named_yaml(kind: str, what: str, name: str) -> dict[str, Any]:
    """registry/KIND/NAME.yaml, or a ConfigError naming the closest and the valid names."""
    data = read_registry_yaml(kind, name)
    if data is None:
        valid = registry_names(kind)
        raise ConfigError(
            f"unknown {what} {name!r}{discovery.closest_hint(name, valid)}; "
            f"valid {what}s: {', '.join(valid)}."
        )
    return data


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)


# -- what older configs say ------------------------------------------------------------
# keys a built-in plugin no longer has, which saved configs of earlier runs still hold; they
# never changed a number (td read single steps whatever `horizon` said), so they are dropped
RETIRED_KEYS = {("target", "td"): ("horizon",)}


def drop_retired_keys(data: dict[str, Any]) -> None:
    """Remove RETIRED_KEYS from a saved config's sections, in place."""
    for (section, name), keys in RETIRED_KEYS.items():
        node = data.get(section)
        if isinstance(node, dict) and node.get("name") == name:
            for key in keys:
                node.pop(key, None)


def move_transfer_keys(data: dict[str, Any], base_keys: Any = ()) -> list[tuple[str, str]]:
    """Move the transfer settings that older drat kept under `base:` (`base.dynamics_hidden`,
    `base.transfer_batch_size`, ...: TransferSettings.BASE_KEYS) to the `transfer:` section
    of the config layer `data`, in place, under their new names; a key the base's own
    Config declares (`base_keys`) stays its. A value the layer also gives under
    `transfer:` wins. The moves as (old, new) dotted keys, in the layer's order."""
    base = data.get("base")
    if not isinstance(base, dict):
        return []
    moved = [k for k in base if k in TransferSettings.BASE_KEYS and k not in base_keys]
    if not moved:
        return []
    transfer = data.get("transfer")
    transfer = dict(transfer) if isinstance(transfer, dict) else {}
    for old in moved:
        transfer.setdefault(TransferSettings.BASE_KEYS[old], base.pop(old))
    data["transfer"] = transfer
    return [(f"base.{old}", f"transfer.{TransferSettings.BASE_KEYS[old]}") for old in moved]


def moved_notice(where: str, moves: list[tuple[str, str]]) -> str:
    """The one line that says a layer's transfer settings were read under their new keys."""
    shown = ", ".join(f"{old} → {new}" for old, new in moves)
    old = "transfer settings under their old `base:` keys"
    return f"{where}: {old}, read as `transfer:` keys: {shown}."


_NOTICED: set[str] = set()


def notice(message: str) -> None:
    """A one-line note on stderr (before a command's own output), once per process: a
    command that reads the same saved config twice (drat estimate reads a checkpoint's)
    says it once."""
    if message in _NOTICED:
        return
    _NOTICED.add(message)
    print(f"note: {message}", file=sys.stderr, flush=True)
