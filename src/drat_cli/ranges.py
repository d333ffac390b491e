"""The `RANGES` language: the valid values a plugin's `Config` declares, and the check of a
composed config against them.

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

A plugin built directly from Python (`Target(cfg)`, `Target()` in tests), not from a
composed config, checks its config with the same rules in its constructor
(`check_config`, public as `drat_cli.plugin.check_config`): the ranges live in `RANGES`
only, never in a hand-written check beside them.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from typing import Any

from omegaconf import DictConfig, OmegaConf

from drat_cli import discovery
from drat_cli.config import PLUGIN_GROUP_OF, SECTIONS, ConfigError, RunConfig
from drat_cli.transfer.settings import TransferSettings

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
    raise ConfigError(f"malformed range {spec!r} (see drat_cli.ranges for the forms).")


def _plain(node: Any) -> Any:
    if isinstance(node, DictConfig):
        return OmegaConf.to_container(node, resolve=True)
    if OmegaConf.is_list(node):
        return OmegaConf.to_container(node, resolve=True)
    return node


def _config_classes(cfg: DictConfig) -> dict[str, type]:
    out: dict[str, type] = {"run": RunConfig, "transfer": TransferSettings}
    for section, group in PLUGIN_GROUP_OF.items():
        try:
            plugin = discovery.load(group, str(cfg[section].name))
        except discovery.PluginError as exc:
            raise ConfigError(str(exc)) from None
        config_cls = getattr(plugin, "Config", None)
        if isinstance(config_cls, type) and is_dataclass(config_cls):
            out[section] = config_cls
    return out


def section_problems(
    section: str, values: Mapping[str, Any], ranges: Mapping[str, str], context: dict[str, Any]
) -> list[str]:
    """`section.key=value problem` for each of `values` outside its range in `ranges` (and
    each NaN float, declared or not)."""
    problems = []
    for key, value in values.items():
        if key in ranges:
            problem = range_problem(value, ranges[key], context)
        elif isinstance(value, float) and math.isnan(value):
            problem = "must be a number, not nan"
        else:
            problem = None
        if problem:
            problems.append(f"{section}.{key}={value!r} {problem}")
    return problems


def _message(problems: list[str], where: str = "") -> str:
    origin = f" in {where}" if where else ""
    return (
        f"invalid config value{'s' if len(problems) > 1 else ''}{origin}: "
        + "; ".join(problems)
        + "."
    )


def check_ranges(cfg: DictConfig, where: str = "") -> None:
    """Refuse a config any of whose values lies outside its declared range (all at once)."""
    classes = _config_classes(cfg)
    family = discovery.load(PLUGIN_GROUP_OF["env"], str(cfg.env.name))
    horizon = getattr(family, "max_path_length", None)
    context = {"horizon": horizon if isinstance(horizon, int) else None}
    problems = []
    for section in SECTIONS:
        ranges = declared_ranges(classes[section]) if section in classes else {}
        problems += section_problems(section, _plain(cfg[section]), ranges, context)
    if problems:
        raise ConfigError(_message(problems, where))


def _config_values(cfg: Any, ranges: Mapping[str, str]) -> dict[str, Any]:
    if isinstance(cfg, DictConfig):
        return dict(_plain(cfg))
    if is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: _plain(getattr(cfg, f.name)) for f in fields(cfg)}
    if isinstance(cfg, Mapping):
        return {str(k): _plain(v) for k, v in cfg.items()}
    return {k: _plain(getattr(cfg, k)) for k in ranges if hasattr(cfg, k)}


def check_config(cfg: Any, config_cls: type, section: str, horizon: int | None = None) -> None:
    """Raise ValueError when a value of the plugin config `cfg` (its `Config` dataclass, or
    a DictConfig or mapping with its keys) lies outside the `RANGES` that `config_cls`
    declares: the check a composed config gets (`check_ranges`), for a plugin built
    directly. `section` names the config section in the message (`target`, `relabel`,
    `base`); a range bound by `horizon` is checked only when `horizon` is given."""
    ranges = declared_ranges(config_cls)
    values = _config_values(cfg, ranges)
    problems = section_problems(section, values, ranges, {"horizon": horizon})
    if problems:
        raise ValueError(_message(problems))
