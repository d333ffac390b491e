"""Plugin discovery through Python entry points, loaded lazily, with errors that help.

Built-ins are registered in pyproject.toml exactly like a third-party package registers
its plugins, so there is one discovery path for both. Nothing is imported until a command
asks for it by name (or `drat list` asks for everything).

Names: a plugin is chosen by its entry point's name, or as `DISTRIBUTION:NAME` (such as
`drat-example:example-line`), which picks that distribution's entry. When a plugin
registers the name of a built-in, the plain name keeps meaning the built-in and the plugin
is listed as shadowed (choose it as `DISTRIBUTION:NAME`); two third-party distributions
registering one name make the plain name an error naming both.

Entry points in a group that starts with `drat.` but is none of the five (`drat.relabeler`
for `drat.relabelers`) are never loaded; `stray_entry_points` finds them so that commands
can warn about them.
"""

from __future__ import annotations

import difflib
import re
import time
from dataclasses import dataclass
from functools import cache
from importlib.metadata import EntryPoint, distributions, entry_points
from typing import Any

from drat_cli.api import PLUGIN_GROUPS

SHORT_GROUPS = {g.split(".", 1)[1]: g for g in PLUGIN_GROUPS}
BUILTIN_DISTRIBUTION = "drat-cli"  # the distribution whose entry points are the built-ins


# What importing a plugin may raise that makes it a failed plugin rather than the end of
# the command: any Exception, and SystemExit (a module calling sys.exit() at import).
# KeyboardInterrupt is left alone: Ctrl-C still stops drat.
LOAD_ERRORS = (Exception, SystemExit)


class PluginError(Exception):
    """A plugin cannot be found or loaded; the message says what to do instead."""


@dataclass(frozen=True)
class PluginInfo:
    name: str  # the name that selects it: NAME, or DISTRIBUTION:NAME when shadowed
    group: str
    distribution: str
    version: str
    status: str  # "ok", "shadowed: ..." or "error: ..."


@dataclass(frozen=True)
class StrayEntryPoint:
    """An entry point in a `drat.*` group that drat does not read."""

    group: str
    name: str
    distribution: str
    version: str

    def warning(self) -> str:
        hint = closest_hint(self.group, PLUGIN_GROUPS)
        return (
            f"{self.distribution} {self.version} registers {self.name!r} in the entry-point "
            f"group {self.group!r}, which drat does not read{hint}; drat's groups are "
            f"{', '.join(PLUGIN_GROUPS)}."
        )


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
    """(distribution name, version) of the package that registers `ep`, read once per
    distribution object (each read parses its METADATA file; `compose` asks several times)."""
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "unknown", "unknown"
    known = getattr(dist, "_drat_name_version", None)
    if known is None:
        known = (dist.metadata["Name"] or dist.name, dist.version)
        try:
            dist._drat_name_version = known
        except AttributeError:  # a finder's own Distribution type without a __dict__
            pass
    return known


def normalise_distribution(name: str) -> str:
    """A distribution name as packaging compares them: `Drat_Example` is `drat-example`."""
    return re.sub(r"[-_.]+", "-", name).lower()


def is_builtin(ep: EntryPoint) -> bool:
    return normalise_distribution(_dist_of(ep)[0]) == BUILTIN_DISTRIBUTION


def qualified_name(ep: EntryPoint) -> str:
    """`DISTRIBUTION:NAME`, the spelling that always selects this entry point."""
    return f"{normalise_distribution(_dist_of(ep)[0])}:{ep.name}"


def split_name(name: str) -> tuple[str | None, str]:
    """(distribution or None, plain name) of `NAME` or `DISTRIBUTION:NAME`."""
    dist, sep, plain = name.rpartition(":")
    return (normalise_distribution(dist), plain) if sep else (None, name)


@cache
def _entry_points(group: str) -> dict[str, tuple[EntryPoint, ...]]:
    found: dict[str, dict[tuple[str, str], EntryPoint]] = {}
    for ep in entry_points(group=group):
        found.setdefault(ep.name, {})[(_dist_of(ep)[0], ep.value)] = ep
    return {name: tuple(sorted(eps.values(), key=_order)) for name, eps in sorted(found.items())}


def _order(ep: EntryPoint) -> tuple[bool, str]:
    """The built-in first, then by distribution: messages list clashing entries alike."""
    return (not is_builtin(ep), normalise_distribution(_dist_of(ep)[0]))


@cache
def stray_entry_points() -> tuple[StrayEntryPoint, ...]:
    """Entry points in groups that start with `drat.` but are not one of the five."""
    out = []
    for dist in distributions():
        for ep in dist.entry_points:
            if ep.group.startswith("drat.") and ep.group not in PLUGIN_GROUPS:
                name = dist.metadata["Name"] or dist.name
                out.append(StrayEntryPoint(ep.group, ep.name, name, dist.version))
    return tuple(sorted(set(out), key=lambda s: (s.group, s.name, s.distribution)))


def clear_cache() -> None:
    """Forget discovered entry points (after installing a plugin into this process)."""
    _entry_points.cache_clear()
    stray_entry_points.cache_clear()


def names(group: str) -> list[str]:
    return list(_entry_points(normalise_group(group)))


def _kind(group: str) -> str:
    short = group.split(".", 1)[1]
    return short[:-1] if short.endswith("s") else short


def label(group: str, name: str) -> str:
    """`relabeler 'air' (drat-cli 0.1.0)`: a plugin as error messages name it."""
    group = normalise_group(group)
    try:
        dist, version = _dist_of(entry_point(group, name))
    except PluginError:
        dist, version = "unknown", "unknown"
    return f"{_kind(group)} {name!r} ({dist} {version})"


def _stray_hint(group: str, name: str) -> str:
    """Where an unknown name is registered in a misspelt group, if it is."""
    stray = [s for s in stray_entry_points() if s.name == name]
    if not stray:
        return ""
    s = stray[0]
    return (
        f" ({s.distribution} {s.version} registers {name!r} in the group {s.group!r}, which "
        f"drat does not read; it belongs in {group!r})"
    )


def entry_point(group: str, name: str) -> EntryPoint:
    """The entry point `name` (NAME or DISTRIBUTION:NAME) selects in `group`."""
    group = normalise_group(group)
    eps = _entry_points(group)
    dist, plain = split_name(name)
    if plain not in eps:
        valid = ", ".join(eps) or "(none installed)"
        raise PluginError(
            f"unknown {_kind(group)} {name!r}{closest_hint(plain, eps)}; valid names in "
            f"{group}: {valid}.{_stray_hint(group, plain)}"
        )
    candidates = eps[plain]
    if dist is not None:
        chosen = [ep for ep in candidates if normalise_distribution(_dist_of(ep)[0]) == dist]
        if not chosen:
            owners = ", ".join(qualified_name(ep) for ep in candidates)
            raise PluginError(
                f"no distribution {dist!r} registers {plain!r} in {group}; it is registered "
                f"as {owners}."
            )
        return chosen[0]
    if len(candidates) == 1:
        return candidates[0]
    builtins = [ep for ep in candidates if is_builtin(ep)]
    if builtins:  # a plugin never takes a built-in's name away
        return builtins[0]
    owners = " and ".join(f"{_dist_of(ep)[0]} {_dist_of(ep)[1]} ({ep.value})" for ep in candidates)
    spellings = " or ".join(repr(qualified_name(ep)) for ep in candidates)
    raise PluginError(
        f"the name {plain!r} in {group} is registered twice, by {owners}; choose one as "
        f"{spellings}, or uninstall one of these distributions."
    )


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
            builtin = next((ep for ep in eps if is_builtin(ep)), None)
            for ep in eps:
                dist, version = _dist_of(ep)
                shown = name if len(eps) == 1 or ep is builtin else qualified_name(ep)
                if builtin is not None and ep is not builtin:
                    status = (
                        f"shadowed: the built-in {name!r} keeps the name; choose this as {shown!r}"
                    )
                elif builtin is None and len(eps) > 1:
                    others = [_dist_of(o)[0] for o in eps if o is not ep]
                    status = (
                        f"error: name also registered by {', '.join(others)}; choose this "
                        f"as {shown!r}"
                    )
                else:
                    status = load_status(ep)
                rows.append(PluginInfo(shown, g, dist, version, status))
    return rows


SLOW_IMPORT_S = 1.0  # `drat list` shows a plugin's import time above this


def load_status(ep: EntryPoint) -> str:
    """ "ok" when the entry point imports (with its import time when that is over
    SLOW_IMPORT_S: every command that loads the plugin pays it), else "error: ..."."""
    start = time.perf_counter()
    try:
        ep.load()
    except LOAD_ERRORS as exc:
        return f"error: {type(exc).__name__}: {exc}"
    took = time.perf_counter() - start
    if took > SLOW_IMPORT_S:
        return f"ok, slow import: {took:.1f} s"  # every command that loads it waits this long
    return "ok"
