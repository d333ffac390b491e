"""Method resolution: what a registry method (registry/methods/NAME.yaml) runs.

A method names a relabeler and a value target (`method: {relabel, target}`, with
`relabel_shared_reward` for families whose tasks differ only in dynamics) and optionally a
base (`method.base`, pearl when it names none); its `settings` may set keys of the plugins
it runs. `--method` expands to these (`resolve_run_plugins`), and a run's label is the
method its choices amount to (`method_label`).
"""

from __future__ import annotations

from typing import Any

from drat_cli import discovery
from drat_cli.config import (
    ConfigError,
    _split_section,
    base_layer,
    read_named_yaml,
    registry_names,
)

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
    the plugins it runs, e.g. `drat-paper` AIR's candidates and pool; a base's section may
    hold a `transfer:` mapping, the transfer settings on that base); (layer, kind, name)."""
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
            own = per_plugin[name]
            out.append((base_layer(own) if section == "base" else {section: own}, kind, name))
    return out


def method_plugins(method: str, env: str) -> tuple[str, str]:
    """(relabeler, target) that `--method` names for this family (registry/methods/)."""
    spec = method_spec(method)
    try:
        family = discovery.load("envs", env)
    except discovery.PluginError as exc:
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
