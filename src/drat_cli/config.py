"""Compose one run config from plugin defaults, registry YAML, a user file and overrides.

Layers, later wins:

    plugin Config defaults ← env YAML ← base YAML ← the env YAML's `bases.<base>` section
    ← relabeler YAML ← the env YAML's `relabelers.<relabeler>` section ← target YAML
    ← the method's `settings` (registry/methods/<method>.yaml, its sections for the chosen
    base, relabeler and target) ← --preset (its generic part and its `bases.<base>`
    section, then `envs.<env>` and its `bases.<base>`) ← --config FILE ← key=value overrides

A plugin's YAML comes from its own distribution (`drat_registry/`, see
`drat_cli.plugin_registry`) in the place drat's file has for a built-in, and a plugin
family's preset sections (its distribution's `drat_registry/presets/PRESET.yaml`) are
applied right after drat's preset layer of that name (before its `extends` child).
`drat config show --sources` lists the layers a config was composed of, in order.

Bases have different keys (PEARL's `net_size` is no MAML key), so a preset gives base keys
per base, under `bases: <base>:`; a plain `base:` section in a preset applies to every base.

The env YAML's `bases.<base>` section holds a family's settings for one base (oyster's
per-env configs), so it must beat the base's generic YAML; that is why it is applied right
after it. The result is in struct mode: an unknown key is an error naming the closest key.

Every composed config is range-checked before anything uses it (`check_ranges`). A plugin's
`Config` dataclass declares the valid values of its keys in a class attribute, read for the
dataclass and every dataclass it derives from:

    RANGES: ClassVar[dict[str, str]] = {
        "meta_batch": ">= 1",            # also > X, <= X, < X
        "discount": "[0, 1]",            # intervals: [a, b], (a, b], [a, b), (a, b)
        "replay_buffer_size": ">= horizon",  # horizon: the family's max_path_length
        "critic_reward": "{family, dense}",  # one of these strings
    }

A numeric value must also be finite; a list is checked element by element and `None`
(an optional key left unset) is not checked. NaN is refused for every float key, declared
or not.
"""

from __future__ import annotations

import copy
import difflib
import functools
import math
import re
from dataclasses import dataclass, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import yaml
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException, ValidationError

from drat_cli import registry

SECTIONS = ("run", "env", "base", "relabel", "target")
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


# -- range checks ----------------------------------------------------------------------
_COMPARISON = re.compile(r"^\s*(>=|>|<=|<)\s*(\S+)\s*$")
_INTERVAL = re.compile(r"^\s*([\[(])\s*(\S+)\s*,\s*(\S+)\s*([\])])\s*$")
_CHOICES = re.compile(r"^\s*\{(.*)\}\s*$")


def declared_ranges(config_cls: type) -> dict[str, str]:
    """`RANGES` of a Config dataclass merged over its bases (a subclass may narrow one)."""
    out: dict[str, str] = {}
    for klass in reversed(config_cls.__mro__):
        out.update(vars(klass).get("RANGES", {}) or {})
    return out


def _bound(text: str, context: dict[str, Any], spec: str) -> float | None:
    if text in context:
        value = context[text]
        return None if value is None else float(value)
    try:
        return float(text)
    except ValueError:
        raise ConfigError(
            f"malformed range {spec!r}: {text!r} is neither a number nor one of "
            f"{', '.join(context)}."
        ) from None


def _describe(spec: str, context: dict[str, Any]) -> str:
    named = [f"{k} = {v}" for k, v in context.items() if re.search(rf"\b{k}\b", spec)]
    return spec + (f" ({', '.join(named)})" if named else "")


def range_problem(value: Any, spec: str, context: dict[str, Any]) -> str | None:
    """Why `value` is outside `spec` (see the module docstring), or None when it is inside."""
    if value is None:
        return None
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            problem = range_problem(item, spec, context)
            if problem:
                return f"element {i} ({item!r}) {problem}"
        return None
    choices = _CHOICES.match(spec)
    if choices:
        valid = [c.strip() for c in choices.group(1).split(",")]
        return None if str(value) in valid else f"must be one of {', '.join(valid)}"
    where = ("" if _COMPARISON.match(spec) else "in ") + _describe(spec, context)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"must be a number {where}"
    if not math.isfinite(value):
        return f"must be a finite number {where}"
    cmp = _COMPARISON.match(spec)
    if cmp:
        op, raw = cmp.groups()
        bound = _bound(raw, context, spec)
        if bound is None:
            return None
        ok = {">=": value >= bound, ">": value > bound, "<=": value <= bound, "<": value < bound}
        return None if ok[op] else f"must be {_describe(spec, context)}"
    interval = _INTERVAL.match(spec)
    if interval:
        left, lo_raw, hi_raw, right = interval.groups()
        lo, hi = _bound(lo_raw, context, spec), _bound(hi_raw, context, spec)
        ok_lo = lo is None or (value >= lo if left == "[" else value > lo)
        ok_hi = hi is None or (value <= hi if right == "]" else value < hi)
        return None if ok_lo and ok_hi else f"must lie in {_describe(spec, context)}"
    raise ConfigError(f"malformed range {spec!r} (see drat_cli.config for the forms).")


def _plain(node: Any) -> Any:
    if isinstance(node, DictConfig):
        return OmegaConf.to_container(node, resolve=True)
    if OmegaConf.is_list(node):
        return OmegaConf.to_container(node, resolve=True)
    return node


def _config_classes(cfg: DictConfig) -> dict[str, type]:
    out: dict[str, type] = {"run": RunConfig}
    for section, group in PLUGIN_GROUP_OF.items():
        try:
            plugin = registry.load(group, str(cfg[section].name))
        except registry.PluginError as exc:
            raise ConfigError(str(exc)) from None
        config_cls = getattr(plugin, "Config", None)
        if isinstance(config_cls, type) and is_dataclass(config_cls):
            out[section] = config_cls
    return out


def check_ranges(cfg: DictConfig, where: str = "") -> None:
    """Refuse a config any of whose values lies outside its declared range (all at once)."""
    classes = _config_classes(cfg)
    family = registry.load(PLUGIN_GROUP_OF["env"], str(cfg.env.name))
    horizon = getattr(family, "max_path_length", None)
    context = {"horizon": horizon if isinstance(horizon, int) else None}
    problems = []
    for section in SECTIONS:
        values = _plain(cfg[section])
        ranges = declared_ranges(classes[section]) if section in classes else {}
        for key, value in values.items():
            full = f"{section}.{key}"
            if key in ranges:
                problem = range_problem(value, ranges[key], context)
            elif isinstance(value, float) and math.isnan(value):
                problem = "must be a number, not nan"
            else:
                problem = None
            if problem:
                problems.append(f"{full}={value!r} {problem}")
    if problems:
        origin = f" in {where}" if where else ""
        raise ConfigError(
            f"invalid config value{'s' if len(problems) > 1 else ''}{origin}: "
            + "; ".join(problems)
            + "."
        )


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


def _split_section(data: dict[str, Any], key: str, where: str) -> tuple[dict, dict]:
    data = dict(data)
    special = data.pop(key, None) or {}
    if not isinstance(special, dict):
        raise ConfigError(f"{where}: `{key}` must be a mapping.")
    return data, special


def _check_env_names(per_env: dict[str, Any], where: str) -> None:
    """A preset's `envs:` keys must be task families (a base's keys put there by mistake
    would be silently ignored otherwise)."""
    known = registry.names(PLUGIN_GROUP_OF["env"])
    for env in per_env:
        if env not in known:
            raise ConfigError(
                f"{where}: `envs.{env}` is not a task family{registry.closest_hint(env, known)}; "
                f"the families: {', '.join(known)}."
            )


def plugin_yaml(kind: str, name: str) -> tuple[str, dict[str, Any] | None]:
    """(where, data) of the registry YAML of the plugin `name` of `kind` (envs, bases,
    relabelers, targets): drat's file for a built-in, the plugin's own for a plugin."""
    from drat_cli import plugin_registry

    group = "drat." + kind
    if plugin_registry.is_plugin(group, name):
        found = plugin_registry.plugin_file(kind, group, name)
        if found is None:
            return f"{kind}/{name}.yaml", None
        return found[0], _parse_yaml(found[1], found[0])
    return f"registry/{kind}/{name}.yaml", read_registry_yaml(kind, name)


def plugin_preset_envs(preset: str, env: str) -> tuple[str, dict[str, Any]] | None:
    """(where, section) of the plugin family `env`'s own settings for the preset layer
    `preset`, from its distribution's preset file; None when it has none."""
    from drat_cli import plugin_registry

    found = plugin_registry.preset_section(preset, env)
    if found is None:
        return None
    where, text, plain = found
    try:
        envs = plugin_registry.check_preset_layer(
            _parse_yaml(text, where), where, plugin_registry.own_families(env)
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
            f"unknown {what} {name!r}{registry.closest_hint(name, valid)}; "
            f"valid {what}s: {', '.join(valid)}."
        )
    return data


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
            classes[section] = registry.load(PLUGIN_GROUP_OF[section], name)
        except registry.PluginError as exc:
            raise ConfigError(str(exc)) from None
    from drat_cli.plugincheck import composition_problems, refusal

    problems = composition_problems(
        {s: ("drat." + PLUGIN_GROUP_OF[s], chosen[s], classes[s]) for s in chosen}
    )
    if problems:  # before any key is merged: a bad Config would give misleading key errors
        raise ConfigError(refusal(problems))
    schema = OmegaConf.create({"run": OmegaConf.structured(RunConfig)})
    for section in ("env", "base", "relabel", "target"):
        schema[section] = _schema_node(classes[section], chosen[section])
    OmegaConf.set_struct(schema, True)
    layers: list[tuple[Any, str]] = []  # (layer, where), merged in this order at the end

    def apply(layer: Any, where: str) -> None:
        layers.append((layer, where))

    env_where, env_data = plugin_yaml("envs", env)
    env_yaml, env_bases = _split_section(env_data or {}, "bases", env_where)
    env_yaml, env_relabelers = _split_section(env_yaml, "relabelers", env_where)
    if env_data is not None:
        apply(env_yaml, env_where)
    base_where, base_yaml = plugin_yaml("bases", base)
    if base_yaml:
        apply(base_yaml, base_where)
    if base in env_bases:
        apply({"base": env_bases[base]}, f"{env_where} (bases.{base})")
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
                    apply({"base": per_base[base]}, f"{origin} ({dotted})")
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


DEFAULT_METHOD = "drat"
DEFAULT_BASE = "pearl"


def method_spec(method: str) -> dict[str, Any]:
    """registry/methods/<method>.yaml's `method:` mapping (relabel, target, maybe base)."""
    data = read_named_yaml("methods", "method", method)
    spec = data.get("method", {})
    if not isinstance(spec, dict) or "relabel" not in spec or "target" not in spec:
        raise ConfigError(
            f"registry/methods/{method}.yaml must hold `method:` with `relabel` and `target`."
        )
    return spec


METHOD_SETTING_KINDS = {"base": "bases", "relabel": "relabelers", "target": "targets"}


def method_settings(
    method: str | None, chosen: dict[str, str]
) -> list[tuple[dict[str, Any], str, str]]:
    """The layers a registry method's `settings` gives these plugins: `settings.bases.<base>`,
    `settings.relabelers.<relabeler>`, `settings.targets.<target>` (a method may set keys of
    the plugins it runs, e.g. `drat-paper` AIR's candidates and pool); (layer, kind, name)."""
    if not method or method not in registry_names("methods"):
        return []
    data = read_named_yaml("methods", "method", method)
    where = f"registry/methods/{method}.yaml"
    settings = data.get("settings") or {}
    if not isinstance(settings, dict):
        raise ConfigError(f"{where}: `settings` must be a mapping.")
    out = []
    for section, kind in METHOD_SETTING_KINDS.items():
        _, per_plugin = _split_section(settings, kind, where)
        name = chosen[section]
        if name in per_plugin:
            if not isinstance(per_plugin[name], dict):
                raise ConfigError(f"{where}: `settings.{kind}.{name}` must be a mapping.")
            out.append(({section: per_plugin[name]}, kind, name))
    return out


def method_plugins(method: str, env: str) -> tuple[str, str]:
    """(relabeler, target) that `--method` names for this family (registry/methods/)."""
    spec = method_spec(method)
    try:
        family = registry.load("envs", env)
    except registry.PluginError as exc:
        raise ConfigError(str(exc)) from None
    shared = bool(getattr(family, "shared_reward", False))
    relabel = spec.get("relabel_shared_reward", spec["relabel"]) if shared else spec["relabel"]
    return relabel, spec["target"]


def method_base(method: str) -> str:
    """The base `--method` runs on: its YAML's `method.base`, else pearl (the paper's)."""
    return str(method_spec(method).get("base") or DEFAULT_BASE)


def method_label(env: str, relabel: str, target: str, base: str = DEFAULT_BASE) -> str:
    """The registry method name these choices amount to, else `relabel+target`."""
    for name in registry_names("methods"):
        if method_plugins(name, env) == (relabel, target) and method_base(name) == base:
            return name
    return f"{relabel}+{target}"


def resolve_run_plugins(
    env: str, base: str | None, relabel: str | None, target: str | None, method: str | None
) -> tuple[str, str, str, str]:
    """(base, relabeler, target, method label): --method expands to --relabel/--target and,
    unless --base is given, to the method's base (`method.base`, pearl when it names none);
    what is not given comes from `drat` on pearl."""
    if method and (relabel or target):
        raise ConfigError(
            f"--method {method} already chooses the relabeler and target; give --method or "
            "--relabel/--target, not both."
        )
    if method:
        rel, tgt = method_plugins(method, env)
        chosen = base or method_base(method)
        label = method if chosen == method_base(method) else method_label(env, rel, tgt, chosen)
        return chosen, rel, tgt, label
    chosen = base or DEFAULT_BASE
    default_rel, default_tgt = method_plugins(DEFAULT_METHOD, env)
    rel, tgt = relabel or default_rel, target or default_tgt
    return chosen, rel, tgt, method_label(env, rel, tgt, chosen)


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)


def load_resolved(text: str, where: str) -> DictConfig:
    """Re-compose a saved config (config.yaml or a checkpoint's) against today's schemas."""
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
    cfg = _merge(cfg, data, where)
    check_ranges(cfg, where)
    return cfg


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
