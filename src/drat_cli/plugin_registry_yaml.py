"""Registry YAML that plugins ship: per-family settings and preset sections of their own.

drat's own registry (`registry/` in the repository) holds the YAML of the built-ins. A
plugin distribution holds the YAML of its plugins in the same layout, in a folder
`drat_registry/` inside the top-level package of its entry points' modules (shipped as
package data):

    drat_registry/envs/NAME.yaml        the family NAME's settings (`env:`, `bases:`)
    drat_registry/bases/NAME.yaml       likewise for its bases, relabelers and targets
    drat_registry/relabelers/NAME.yaml
    drat_registry/targets/NAME.yaml
    drat_registry/presets/PRESET.yaml   `envs: {NAME: ...}` sections for its families only

A plugin's file takes the place drat's file of that name has for a built-in (a plugin
never reads drat's file of a built-in it shadows, nor drat its files). A preset file of
a plugin holds only `envs:` sections of families its distribution registers: it is
applied after drat's preset layer of the same name, so that `--preset quick` on a plugin
family runs the plugin's quick settings, and it can never change a built-in's run.
"""

from __future__ import annotations

from importlib import resources
from importlib.metadata import EntryPoint
from typing import Any

from drat_cli import discovery

FOLDER = "drat_registry"


def _owner(group: str, name: str) -> EntryPoint | None:
    """The selected entry point of a plugin, or None for a built-in (or an unknown name)."""
    try:
        ep = discovery.entry_point(group, name)
    except discovery.PluginError:
        return None
    return None if discovery.is_builtin(ep) else ep


def _read(ep: EntryPoint, relative: str) -> tuple[str, str] | None:
    """(where, text) of a file of the distribution's `drat_registry/`, None if absent."""
    package = ep.module.split(".")[0]
    try:
        path = resources.files(package).joinpath(FOLDER, *relative.split("/"))
        if not path.is_file():
            return None
        text = path.read_text(encoding="utf-8")
    except (ModuleNotFoundError, OSError, UnicodeDecodeError):
        return None
    dist, version = discovery._dist_of(ep)
    return f"{dist} {version}: {package}/{FOLDER}/{relative}", text


def plugin_file(kind: str, group: str, name: str) -> tuple[str, str] | None:
    """(where, text) of `drat_registry/KIND/NAME.yaml` of the plugin `name` selects in
    `group`; None for a built-in (its YAML is drat's) or a plugin that ships none."""
    ep = _owner(group, name)
    if ep is None:
        return None
    return _read(ep, f"{kind}/{ep.name}.yaml")


def is_plugin(group: str, name: str) -> bool:
    return _owner(group, name) is not None


def preset_section(preset: str, env: str) -> tuple[str, str, str] | None:
    """(where, text, the family's plain name) of the preset file `preset` that the
    distribution of the plugin family `env` ships; None when it ships none."""
    ep = _owner("drat.envs", env)
    if ep is None:
        return None
    found = _read(ep, f"presets/{preset}.yaml")
    return None if found is None else (*found, ep.name)


def own_families(env: str) -> list[str]:
    """The family names the distribution of the plugin family `env` registers."""
    ep = _owner("drat.envs", env)
    if ep is None:
        return []
    dist = discovery._dist_of(ep)[0]
    return [
        n
        for n, eps in discovery._entry_points("drat.envs").items()
        if any(discovery._dist_of(e)[0] == dist for e in eps)
    ]


def check_preset_layer(data: dict[str, Any], where: str, families: list[str]) -> dict:
    """The `envs:` mapping of a plugin's preset file, refusing anything else in it."""
    other = [k for k in data if k != "envs"]
    if other:
        raise ValueError(
            f"{where}: a plugin's preset file may hold only `envs:` sections of its own "
            f"families ({', '.join(families)}), not `{other[0]}:`; a preset's generic "
            "settings are drat's."
        )
    envs = data.get("envs") or {}
    if not isinstance(envs, dict):
        raise ValueError(f"{where}: `envs` must be a mapping.")
    strangers = [e for e in envs if e not in families]
    if strangers:
        raise ValueError(
            f"{where}: `envs.{strangers[0]}` is not a family of this distribution; a plugin's "
            f"preset file may set only its own families ({', '.join(families)})."
        )
    return envs
