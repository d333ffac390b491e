"""Plugin discovery through Python entry points, loaded lazily, with errors that help.

Built-ins are registered in pyproject.toml exactly like a third-party package registers
its plugins, so there is one discovery path for both. Nothing is imported until a command
asks for it by name (or `drat list` asks for everything).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from functools import cache
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from drat_cli.api import PLUGIN_GROUPS

SHORT_GROUPS = {g.split(".", 1)[1]: g for g in PLUGIN_GROUPS}


# What importing a plugin may raise that makes it a failed plugin rather than the end of
# the command: any Exception, and SystemExit (a module calling sys.exit() at import).
# KeyboardInterrupt is left alone: Ctrl-C still stops drat.
LOAD_ERRORS = (Exception, SystemExit)


class PluginError(Exception):
    """A plugin cannot be found or loaded; the message says what to do instead."""


@dataclass(frozen=True)
class PluginInfo:
    name: str
    group: str
    distribution: str
    version: str
    status: str  # "ok" or "error: ..."


def normalise_group(group: str) -> str:
    if group in PLUGIN_GROUPS:
        return group
    if group in SHORT_GROUPS:
        return SHORT_GROUPS[group]
    valid = ", ".join(list(SHORT_GROUPS) + list(PLUGIN_GROUPS))
    raise PluginError(
        f"unknown plugin group {group!r}{closest_hint(group, SHORT_GROUPS)}; valid groups: {valid}."
    )


def closest_hint(name: str, candidates) -> str:
    match = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.5)
    return f" (did you mean {match[0]!r}?)" if match else ""


def _dist_of(ep: EntryPoint) -> tuple[str, str]:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "unknown", "unknown"
    return dist.metadata["Name"] or dist.name, dist.version


@cache
def _entry_points(group: str) -> dict[str, tuple[EntryPoint, ...]]:
    found: dict[str, dict[tuple[str, str], EntryPoint]] = {}
    for ep in entry_points(group=group):
        found.setdefault(ep.name, {})[(_dist_of(ep)[0], ep.value)] = ep
    return {name: tuple(eps.values()) for name, eps in sorted(found.items())}


def names(group: str) -> list[str]:
    return list(_entry_points(normalise_group(group)))


def entry_point(group: str, name: str) -> EntryPoint:
    group = normalise_group(group)
    eps = _entry_points(group)
    if name not in eps:
        short = group.split(".", 1)[1]
        valid = ", ".join(eps) or "(none installed)"
        raise PluginError(
            f"unknown {short[:-1] if short.endswith('s') else short} {name!r}"
            f"{closest_hint(name, eps)}; valid names in {group}: {valid}."
        )
    candidates = eps[name]
    if len(candidates) > 1:
        owners = " and ".join(
            f"{_dist_of(ep)[0]} {_dist_of(ep)[1]} ({ep.value})" for ep in candidates
        )
        raise PluginError(
            f"the name {name!r} in {group} is registered twice, by {owners}; "
            "uninstall one of these distributions or rename its entry point."
        )
    return candidates[0]


def load(group: str, name: str) -> Any:
    """The plugin class registered as `name` in `group`."""
    ep = entry_point(group, name)
    try:
        return ep.load()
    except LOAD_ERRORS as exc:  # a broken plugin must not become a traceback
        dist, version = _dist_of(ep)
        raise PluginError(
            f"plugin {name!r} ({group}, from {dist} {version}, {ep.value}) failed to load: "
            f"{type(exc).__name__}: {exc}"
        ) from exc


def list_plugins(group: str | None = None) -> list[PluginInfo]:
    """Every registered plugin with its origin and whether it imports."""
    groups = [normalise_group(group)] if group else list(PLUGIN_GROUPS)
    rows: list[PluginInfo] = []
    for g in groups:
        for name, eps in _entry_points(g).items():
            for ep in eps:
                dist, version = _dist_of(ep)
                if len(eps) > 1:
                    others = [_dist_of(o)[0] for o in eps if o is not ep]
                    status = f"error: name also registered by {', '.join(others)}"
                else:
                    try:
                        ep.load()
                        status = "ok"
                    except LOAD_ERRORS as exc:
                        status = f"error: {type(exc).__name__}: {exc}"
                rows.append(PluginInfo(name, g, dist, version, status))
    return rows
