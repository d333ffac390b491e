"""Compose one run config from plugin defaults, registry YAML, a user file and overrides.

Layers, later wins:

    plugin Config defaults (and the `transfer:` section's, with the base's own
    `transfer_defaults`) ← env YAML ← base YAML ← the env YAML's `bases.<base>` section
    ← relabeler YAML ← the env YAML's `relabelers.<relabeler>` section ← target YAML
    ← the method's `settings` (registry/methods/<method>.yaml, its sections for the chosen
    base, relabeler and target) ← --preset (its generic part and its `bases.<base>`
    section, then `envs.<env>` and its `bases.<base>`) ← --config FILE ← key=value overrides

A plugin's YAML comes from its own distribution (`drat_registry/`, see
`drat_cli.plugin_registry_yaml`) in the place drat's file has for a built-in, and a plugin
family's preset sections (its distribution's `drat_registry/presets/PRESET.yaml`) are
applied right after drat's preset layer of that name (before its `extends` child).
`drat config show --sources` lists the layers a config was composed of, in order.

Bases have different keys (PEARL's `net_size` is no MAML key), so a preset gives base keys
per base, under `bases: <base>:`; a plain `base:` section in a preset applies to every base.
The sample transfer's settings are one section for every base, `transfer:`; a `transfer:`
mapping inside a `bases: <base>:` section (of an env YAML, a preset or a method's
`settings`) gives that base's transfer settings.

The env YAML's `bases.<base>` section holds a family's settings for one base (oyster's
per-env configs), so it must beat the base's generic YAML; that is why it is applied right
after it. The result is in struct mode: an unknown key is an error naming the closest key.

Every composed config is range-checked (`drat_cli.ranges`) unless the caller asks it not to
be; `load_resolved` re-composes a saved config. A layer or saved config that still names
the transfer settings by their old `base:` keys (`base.transfer_batch_size=64`, a
config.yaml of an older drat) is read with them moved to `transfer:`, and a one-line notice.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any, cast

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException, ValidationError

from drat_cli import discovery
from drat_cli.config import (
    PLUGIN_GROUP_OF,
    ConfigError,
    RunConfig,
    _parse_yaml,
    _schema_node,
    _split_section,
    base_layer,
    drop_retired_keys,
    move_transfer_keys,
    moved_notice,
    notice,
    plugin_preset_envs,
    plugin_yaml,
    read_named_yaml,
    read_text_file,
    transfer_node,
)
from drat_cli.methods import method_settings
from drat_cli.ranges import check_ranges
from drat_cli.transfer.settings import TransferSettings


def _keys_of(node: Any, prefix: str = "") -> list[str]:
    out = []
    if isinstance(node, DictConfig):
        for key in node.keys():
            full = prefix + str(key)
            out.append(full)
            out.extend(_keys_of(node._get_node(key), f"{full}."))
    return out


def _merge_layers(cfg: DictConfig, layers: list[tuple[Any, str]]) -> DictConfig:
    """`cfg` with the layers merged in order. One `OmegaConf.merge` copies `cfg` once, where
    merging layer by layer copies the growing config per layer (most of `compose`'s time);
    when a layer has a bad key or value, the layers are merged again one at a time, so that
    the error names the layer it is in."""
    try:
        merged = OmegaConf.merge(cfg, *(layer for layer, _ in layers))
        assert isinstance(merged, DictConfig)
        return merged
    except (ConfigKeyError, ValidationError):
        for layer, where in layers:
            cfg = _merge(cfg, layer, where)
        return cfg


def _merge(cfg: DictConfig, layer: dict[str, Any] | DictConfig, where: str) -> DictConfig:
    try:
        merged = OmegaConf.merge(cfg, layer)
        assert isinstance(merged, DictConfig)
        return merged
    except ConfigKeyError as exc:
        key = exc.full_key or str(exc.key)
        close = difflib.get_close_matches(key, _keys_of(cfg), n=1, cutoff=0.4)
        hint = f"; the closest valid key is {close[0]!r}" if close else ""
        raise ConfigError(f"unknown config key {key!r} in {where}{hint}.") from None
    except ValidationError as exc:
        key = exc.full_key or "?"
        raise ConfigError(
            f"bad value for config key {key!r} in {where}: {str(exc.msg).splitlines()[0]}"
        ) from None
    except OmegaConfBaseException as exc:
        raise ConfigError(f"cannot apply {where}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"cannot apply {where}: it is nested too deeply.") from None


def parse_overrides(overrides: list[str]) -> DictConfig:
    bad = [o for o in overrides if "=" not in o or o.startswith("=")]
    if bad:
        raise ConfigError(
            f"override {bad[0]!r} is not of the form key=value (for example base.meta_batch=8)."
        )
    try:
        return OmegaConf.from_dotlist(list(overrides))
    except OmegaConfBaseException as exc:
        raise ConfigError(f"cannot parse overrides {overrides}: {exc}") from None


def _check_env_names(per_env: dict[str, Any], where: str) -> None:
    """A preset's `envs:` keys must be task families (a base's keys put there by mistake
    would be silently ignored otherwise)."""
    known = discovery.names(PLUGIN_GROUP_OF["env"])
    for env in per_env:
        if env not in known:
            raise ConfigError(
                f"{where}: `envs.{env}` is not a task family{discovery.closest_hint(env, known)}; "
                f"the families: {', '.join(known)}."
            )


def preset_layers(preset: str) -> list[tuple[str, dict]]:
    """The YAML layers of a preset, the ones it `extends` first (cpu-long extends cpu)."""
    layers: list[tuple[str, dict]] = []
    name: str | None = preset
    while name is not None:
        if any(name == seen for seen, _ in layers):
            chain = " → ".join([*(n for n, _ in layers), name])
            raise ConfigError(f"presets extend each other in a circle: {chain}.")
        data = dict(read_named_yaml("presets", "preset", name))
        parent = data.pop("extends", None)
        if parent is not None and not isinstance(parent, str):
            raise ConfigError(
                f"registry/presets/{name}.yaml: `extends` must name one preset, got {parent!r}."
            )
        layers.append((name, data))
        name = parent
    return layers[::-1]


def compose(
    env: str,
    base: str,
    relabel: str,
    target: str,
    preset: str | None = None,
    config_file: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    backend: str | None = None,
    check: bool = True,
    sources: list[str] | None = None,
    method: str | None = None,
) -> DictConfig:
    """The resolved run config for these plugins (see the module docstring for the order),
    range-checked unless `check` is False; the layers applied are appended to `sources`.
    `method`: the registry method the run is (its label), whose `settings` apply."""
    applied: list[str] = [] if sources is None else sources
    chosen = {"env": env, "base": base, "relabel": relabel, "target": target}
    classes = {}
    for section, name in chosen.items():
        try:
            classes[section] = discovery.load(PLUGIN_GROUP_OF[section], name)
        except discovery.PluginError as exc:
            raise ConfigError(str(exc)) from None
    from drat_cli.plugin_checks import composition_problems, refusal

    problems = composition_problems(
        {s: ("drat." + PLUGIN_GROUP_OF[s], chosen[s], classes[s]) for s in chosen}
    )
    if problems:  # before any key is merged: a bad Config would give misleading key errors
        raise ConfigError(refusal(problems))
    schema = OmegaConf.create({"run": OmegaConf.structured(RunConfig)})
    for section in ("env", "base", "relabel", "target"):
        schema[section] = _schema_node(classes[section], chosen[section])
    schema["transfer"] = transfer_node(classes["base"])
    OmegaConf.set_struct(schema, True)
    base_keys = frozenset(str(k) for k in schema.base.keys())
    layers: list[tuple[Any, str]] = []  # (layer, where), merged in this order at the end

    def apply(layer: Any, where: str) -> None:
        layers.append((with_transfer_keys_moved(layer, where, base_keys), where))

    env_where, env_data = plugin_yaml("envs", env)
    env_yaml, env_bases = _split_section(env_data or {}, "bases", env_where)
    env_yaml, env_relabelers = _split_section(env_yaml, "relabelers", env_where)
    if env_data is not None:
        apply(env_yaml, env_where)
    base_where, base_yaml = plugin_yaml("bases", base)
    if base_yaml:
        apply(base_yaml, base_where)
    if base in env_bases:
        apply(base_layer(env_bases[base]), f"{env_where} (bases.{base})")
    for section, kind in (("relabel", "relabelers"), ("target", "targets")):
        where, layer = plugin_yaml(kind, chosen[section])
        if layer:
            apply(layer, where)
        if section == "relabel" and relabel in env_relabelers:
            apply({"relabel": env_relabelers[relabel]}, f"{env_where} (relabelers.{relabel})")
    for layer, kind, label in method_settings(method, chosen):
        apply(layer, f"registry/methods/{method}.yaml (settings.{kind}.{label})")
    if preset:
        for name, data in preset_layers(preset):
            where = f"registry/presets/{name}.yaml"
            generic, per_env = _split_section(data, "envs", where)
            _check_env_names(per_env, where)
            # (layer, its file, what errors call it, the section's dotted label)
            parts = [
                (generic, where, f"preset {name!r}", ""),
                (per_env.get(env), where, f"preset {name!r}", f"envs.{env}"),
            ]
            own = plugin_preset_envs(name, env)  # a plugin family's own, after drat's
            if own is not None:
                parts.append((own[1], own[0], own[0], f"envs.{env}"))
            for part, source, origin, label in parts:
                if part is None:
                    continue
                if not isinstance(part, dict):
                    raise ConfigError(f"{source}: `{label}` must be a mapping.")
                part, per_base = _split_section(part, "bases", source)
                apply(part, f"{origin} ({label})" if label else origin)
                if base in per_base:  # this base's own keys (each base has its own schema)
                    dotted = f"{label}.bases.{base}" if label else f"bases.{base}"
                    apply(base_layer(per_base[base]), f"{origin} ({dotted})")
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"config file {str(path)!r} does not exist.")
        text = read_text_file(path, "config file")
        apply(_parse_yaml(text, str(path)), f"config file {path}")
    if backend:
        apply({"env": {"backend": backend}}, "--backend")
    if overrides:
        apply(parse_overrides(list(overrides)), "the command-line overrides")
    cfg = _merge_layers(schema, layers)
    applied.extend(where for _, where in layers)
    for section, name in chosen.items():
        if "name" in cfg[section] and cfg[section].name != name:
            raise ConfigError(
                f"{section}.name is {cfg[section].name!r} but the {section} chosen is {name!r}; "
                f"choose plugins with --{section} rather than by overriding {section}.name."
            )
    if check:
        check_ranges(cfg)
    return cfg


def with_transfer_keys_moved(layer: Any, where: str, base_keys: frozenset[str]) -> Any:
    """`layer` with the transfer settings it names by their old `base:` keys moved to the
    `transfer:` section (drat_cli.config.move_transfer_keys), and a notice when it did."""
    base = layer.get("base") if isinstance(layer, (dict, DictConfig)) else None
    old = set(TransferSettings.BASE_KEYS) - base_keys
    if not isinstance(base, (dict, DictConfig)) or not old & {str(k) for k in base}:
        return layer
    if isinstance(layer, DictConfig):  # the command-line overrides
        layer = OmegaConf.to_container(layer)
    plain = cast(dict[str, Any], dict(layer))
    plain["base"] = dict(plain["base"])
    notice(moved_notice(where, move_transfer_keys(plain, base_keys)))
    return plain


def load_resolved(text: str, where: str, quiet: bool = False) -> DictConfig:
    """Re-compose a saved config (config.yaml or a checkpoint's) against today's schemas.
    A config of an older drat is read as today's: retired keys dropped, the transfer
    settings it keeps under `base:` moved to `transfer:` (with a notice, unless `quiet`)."""
    data = _parse_yaml(text, where)
    try:
        names = {s: data[s]["name"] for s in ("env", "base", "relabel", "target")}
    except (KeyError, TypeError):
        raise ConfigError(
            f"{where} is not a drat run config (no env/base/relabel/target names)."
        ) from None
    for section, name in names.items():
        if not isinstance(name, str):
            raise ConfigError(f"{where}: {section}.name must be a plugin name, not {name!r}.")
    drop_retired_keys(data)
    run = data.get("run")
    method = run.get("method") if isinstance(run, dict) else None
    method = method if isinstance(method, str) else None
    cfg = compose(
        names["env"], names["base"], names["relabel"], names["target"], check=False, method=method
    )
    moves = move_transfer_keys(data, frozenset(str(k) for k in cfg.base.keys()))
    if moves and not quiet:
        notice(moved_notice(where, moves))
    cfg = _merge(cfg, data, where)
    check_ranges(cfg, where)
    return cfg
