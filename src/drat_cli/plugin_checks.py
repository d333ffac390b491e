"""`drat check`: each plugin built from its Config and checked against its protocol.

A plugin that imports can still fail deep inside a run: a method that takes other
arguments than drat passes, a relabeler without `mode`, a `reward` without `dense`, a
`state_dict` that a checkpoint cannot hold. These checks find such mistakes in seconds,
one line per problem, and `drat train` runs them on the plugins it is about to use
before it writes anything (`run_problems`).

Three layers, each needing less of the plugin than the next:

- `class_problems`: the `Config` dataclass (a `name` key; a family's has FamilyConfig's
  keys; a base's `transfer_defaults` are `transfer:` keys) and the constructor's
  signature, from the class alone (config composition uses
  this, so that a bad Config is named before its keys are);
- `member_problems` (drat_cli.conformance): members, types and signatures of a built
  plugin against its protocol in drat_cli.api;
- `behaviour_problems`: one call of what a protocol's contract promises: the family's
  `reward(..., dense=True)` on the relabelers' broadcast shapes, a target's `targets` on
  two small windows, a `state_dict()` round trip through `torch.save` and
  `torch.load(weights_only=True)`, then `load_state_dict` of it.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, is_dataclass
from typing import Any

import numpy as np
import torch

from drat_cli import api, checkpoint, discovery
from drat_cli.config import _schema_node
from drat_cli.conformance import member_problems
from drat_cli.envs.common import FamilyConfig
from drat_cli.transfer.settings import default_values

PROTOCOLS: dict[str, type] = {
    "drat.envs": api.TaskFamily,
    "drat.backends": api.Backend,
    "drat.bases": api.Base,
    "drat.relabelers": api.Relabeler,
    "drat.targets": api.ValueTarget,
}
# how drat builds a plugin of each group (the positional arguments it passes)
CONSTRUCTION: dict[str, tuple[str, ...]] = {
    "drat.envs": ("cfg",),
    "drat.backends": (),
    "drat.bases": ("cfg", "family", "backend", "relabeler", "target"),
    "drat.relabelers": ("cfg",),
    "drat.targets": ("cfg",),
}
SECTION_OF = {
    "drat.envs": "env",
    "drat.bases": "base",
    "drat.relabelers": "relabel",
    "drat.targets": "target",
}
FAMILY_KEYS = tuple(f.name for f in fields(FamilyConfig))


@dataclass(frozen=True)
class CheckResult:
    """The problems found in one plugin (empty: it passed)."""

    name: str
    group: str
    distribution: str
    version: str
    problems: tuple[str, ...]


# -- from the class alone -------------------------------------------------------------
def class_problems(group: str, cls: Any) -> list[str]:
    """What is wrong with a plugin class before anything is built from it."""
    problems = []
    config = getattr(cls, "Config", None)
    if config is None or not is_dataclass(config) or not isinstance(config, type):
        what = "no `Config`" if config is None else f"a `Config` ({config!r}) that is not"
        problems.append(
            f"has {what} dataclass: every plugin declares its config keys and their "
            "defaults as `Config`, a dataclass with a `name` key"
        )
    else:
        keys = [f.name for f in fields(config)]
        if group != "drat.backends" and "name" not in keys:
            problems.append(f"`Config` ({config.__name__}) has no `name` key (name: str = ...)")
        missing = [k for k in FAMILY_KEYS if k not in keys]
        if group == "drat.envs" and missing:
            problems.append(
                f"`Config` ({config.__name__}) lacks the keys every family has: "
                f"{', '.join(missing)}; subclass drat_cli.plugin.FamilyConfig"
            )
    if group == "drat.bases":
        problems += transfer_defaults_problems(getattr(cls, "transfer_defaults", None))
    if not isinstance(cls, type):
        return [*problems, f"is a {type(cls).__name__}, not a class"]
    problem = constructor_problem(group, cls)
    if problem:
        problems.append(problem)
    return problems


def transfer_defaults_problems(own: Any) -> list[str]:
    """A base's `transfer_defaults` must be None or a mapping of `transfer:` keys."""
    if own is None:
        return []
    keys = default_values()
    if not isinstance(own, Mapping):
        return [f"`transfer_defaults` is a {type(own).__name__}, not a mapping of `transfer:` keys"]
    unknown = sorted(str(k) for k in own if k not in keys)
    if unknown:
        return [
            f"`transfer_defaults` names {', '.join(unknown)}, which are not `transfer:` keys; "
            f"the keys: {', '.join(keys)}"
        ]
    return []


def constructor_problem(group: str, cls: type) -> str | None:
    args = CONSTRUCTION[group]
    try:
        sig = inspect.signature(cls)
    except (TypeError, ValueError):
        return None
    calls = [args] if group != "drat.envs" else [args, ()]  # `drat envs show`: Family()
    for call in calls:
        try:
            sig.bind(*call)
        except TypeError as exc:
            return (
                f"`{cls.__name__}{sig}` cannot be built as drat builds it, "
                f"`{cls.__name__}({', '.join(call)})`: {exc}"
            )
    return None


# -- one call each --------------------------------------------------------------------
def family_problems(family: Any) -> list[str]:
    """The family's reward on the relabelers' shapes (task ids [K, 1, 1] against states
    [1, M, T, state_dim]), plain and dense, and the protocols of the backends it lists."""
    problems = []
    for backend in tuple(getattr(family, "backends", ()) or ()):
        try:
            proto = api.optional_member(
                discovery.load("backends", backend), api.Backend, "family_protocol"
            )
        except discovery.PluginError as exc:
            problems.append(f"lists the backend {backend!r}, which cannot be used: {exc}")
            continue
        if isinstance(proto, type):
            skip = frozenset(m for m in dir(api.TaskFamily) if not m.startswith("_"))
            for p in member_problems(family, proto, skip=skip | _annotations(api.TaskFamily)):
                problems.append(f"for the {backend!r} backend ({proto.__name__}): {p}")
    try:
        ids = np.asarray(family.train_ids, dtype=np.int64)[:2].reshape(-1, 1, 1)
        state = np.zeros((1, 2, 3, int(family.state_dim)))
        action = np.zeros((1, 2, 3, int(family.action_dim)))
    except Exception:  # a missing or malformed member: member_problems names it
        return problems
    shape = (len(ids), 2, 3)
    for dense in (False, True):
        call = (
            f"reward(task_ids{list(ids.shape)}, state{list(state.shape)}, action, next_state, "
            f"dense={dense})"
        )
        try:
            r = family.reward(ids, state, action, state, dense=dense)
        except Exception as exc:  # a plugin's own bug: report it, one line
            problems.append(f"`{call}` raised {type(exc).__name__}: {_first_line(exc)}")
            break
        got = np.shape(r)
        if got != shape:
            problems.append(
                f"`{call}` returned shape {got}, not {shape}: task ids must broadcast against "
                "state.shape[:-1]"
            )
            break
    return problems


def _annotations(proto: type) -> frozenset[str]:
    import typing

    return frozenset(typing.get_type_hints(proto))


def probe_windows(target: Any) -> api.TransferWindows:
    """Two windows of min(horizon, 4) steps, all zeros but `valid` and `w_d` (ones)."""
    horizon = max(1, min(int(target.horizon), 4))
    z = torch.zeros(2, horizon)
    return api.TransferWindows(
        reward=z,
        done=torch.zeros(2, horizon, dtype=torch.bool),
        valid=torch.ones(2, horizon, dtype=torch.bool),
        v=z,
        q=z,
        v_next=z,
        v_target_next=z,
        log_pi=z,
        behaviour_logp=z,
        w_d=torch.ones(2, horizon),
        source_task=torch.zeros(2, dtype=torch.long),
        target_task=torch.ones(2, dtype=torch.long),
        v_target_model_next=z if bool(getattr(target, "needs_model_next", False)) else None,
        reward_model_next=z if bool(getattr(target, "needs_model_next", False)) else None,
    )


def target_problems(target: Any) -> list[str]:
    """`horizon` of at least 1 and `targets` / `values` on two small windows."""
    horizon = getattr(target, "horizon", None)
    if isinstance(horizon, int) and horizon < 1:
        return [f"`horizon` is {horizon}: the window length H must be at least 1"]
    w = probe_windows(target)
    shape = tuple(w.valid.shape)
    problems = []
    try:
        out = target.targets(w, 0.99, 0.0)
    except Exception as exc:  # a plugin's own bug: report it, one line
        return [f"`targets(windows[2, {shape[1]}], 0.99, 0.0)` raised {_raised(exc)}"]
    if not (isinstance(out, tuple) and len(out) in (4, 5)):
        problems.append(
            f"`targets` returned a {type(out).__name__}, not a TargetOutput(targets, "
            "diagnostics, rho_var, rho_var_kept[, row_weights])"
        )
    else:
        y, diag = out[0], out[1]
        if not isinstance(y, torch.Tensor) or tuple(y.shape) != shape:
            got = tuple(y.shape) if isinstance(y, torch.Tensor) else type(y).__name__
            problems.append(f"`targets(...).targets` is {got}, not a tensor of shape {shape}")
        if not isinstance(diag, dict):
            problems.append(f"`targets(...).diagnostics` is a {type(diag).__name__}, not a dict")
    try:
        v = target.values(w, 0.99)
    except Exception as exc:  # a plugin's own bug: report it, one line
        return [*problems, f"`values(windows[2, {shape[1]}], 0.99)` raised {_raised(exc)}"]
    if v is not None and (not isinstance(v, torch.Tensor) or tuple(v.shape) != shape):
        problems.append(f"`values` returned {type(v).__name__}, not None or a tensor {shape}")
    return problems


def state_problems(obj: Any, what: str, fresh: Callable[[], Any] | None) -> list[str]:
    """`state_dict()` through a checkpoint's round trip, loaded into a fresh instance."""
    try:
        state = obj.state_dict()
    except Exception as exc:  # a plugin's own bug: report it, one line
        return [f"`state_dict()` raised {_raised(exc)}"]
    problem = checkpoint.weights_only_problem(state, f"{what}.state_dict()")
    if problem:
        return [problem]
    if fresh is None:
        return []
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    loaded = torch.load(buf, map_location="cpu", weights_only=True)
    try:
        fresh().load_state_dict(loaded)
    except Exception as exc:  # a plugin's own bug: report it, one line
        return [
            f"`load_state_dict(state_dict())` after a checkpoint round trip raised {_raised(exc)}"
        ]
    return []


def behaviour_problems(group: str, obj: Any, fresh: Callable[[], Any] | None) -> list[str]:
    if group == "drat.envs":
        return family_problems(obj)
    if group == "drat.targets":
        return target_problems(obj) + state_problems(obj, "target", fresh)
    if group == "drat.relabelers":
        from drat_cli.relabel_probe import select_problems

        return state_problems(obj, "relabel", fresh) + select_problems(obj)
    return []


def _first_line(exc: BaseException) -> str:
    text = checkpoint.plain_text(str(exc)).strip()
    return text.splitlines()[0] if text else ""


def _raised(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {_first_line(exc)}"


# -- one plugin, by name --------------------------------------------------------------
def build(group: str, name: str, cls: Any) -> Any:
    """The plugin as drat builds it for a run, from its Config's defaults (a base: its
    class, since a base needs a whole run to be built)."""
    if group == "drat.backends":
        return cls()
    if group == "drat.bases":
        return cls
    return cls(_schema_node(cls, name))


def check_plugin(group: str, name: str) -> CheckResult:
    """Every check of one plugin; build failures and import errors are problems too."""
    group = discovery.normalise_group(group)
    dist, version = "unknown", "unknown"
    try:
        ep = discovery.entry_point(group, name)
        dist, version = discovery._dist_of(ep)
        cls = discovery.load(group, name)
    except discovery.PluginError as exc:
        return CheckResult(name, group, dist, version, (str(exc),))
    problems = class_problems(group, cls)
    if problems:
        return CheckResult(name, group, dist, version, tuple(problems))
    try:
        obj = build(group, name, cls)
    except Exception as exc:  # a plugin that cannot be built: that is the problem
        what = "its Config's defaults" if group in SECTION_OF else "no argument"
        problems = [f"cannot be built from {what}: {_raised(exc)}"]
        return CheckResult(name, group, dist, version, tuple(problems))
    if group == "drat.envs":
        try:
            cls()
        except Exception as exc:  # `drat envs show` builds it with no argument
            problems.append(
                f"`{cls.__name__}()` (as `drat envs show` builds it) raised {_raised(exc)}"
            )
    is_class = group == "drat.bases"
    problems += member_problems(obj, PROTOCOLS[group], attributes=not is_class)
    if not is_class:
        failed = {p.split("`")[1].split("(")[0] for p in problems if "`" in p}
        fresh = (lambda: build(group, name, cls)) if group in SECTION_OF else None
        problems += [p for p in behaviour_problems(group, obj, fresh) if not _about(p, failed)]
    return CheckResult(name, group, dist, version, tuple(problems))


def _about(problem: str, members: set[str]) -> bool:
    """Whether a behaviour problem is about a member already reported as wrong."""
    return any(f"`{m}(" in problem for m in members)


def check_names(names: list[str]) -> list[CheckResult]:
    """Every plugin called one of `names` (in every group that has one); all plugins when
    `names` is empty. An unknown name is a PluginError."""
    results = []
    if not names:
        for info in discovery.list_plugins():
            results.append(check_plugin(info.group, info.name))
        return results
    for name in names:
        plain = discovery.split_name(name)[1]
        groups = [g for g in api.PLUGIN_GROUPS if plain in discovery.names(g)]
        if not groups:
            every = sorted({n for g in api.PLUGIN_GROUPS for n in discovery.names(g)})
            raise discovery.PluginError(
                f"no plugin is called {name!r}{discovery.closest_hint(plain, every)}; "
                f"`drat list` shows them all.{discovery._stray_hint('its group', plain)}"
            )
        results += [check_plugin(g, name) for g in groups]
    return results


# -- the plugins of a run -------------------------------------------------------------
def run_problems(cfg: Any, parts: list[tuple[str, str, Any]]) -> list[str]:
    """The checks of `check_plugin` on plugins built for a run (`components.build`): `parts`
    are (group, name, instance); each problem is prefixed with the plugin it is about.
    Reads the live instances; the calls that could change one (a target's `targets`,
    `load_state_dict`) go to fresh instances built from the same config section."""
    out = []
    for group, name, obj in parts:
        cls = type(obj)
        problems = class_problems(group, cls) + member_problems(obj, PROTOCOLS[group])
        failed = {p.split("`")[1].split("(")[0] for p in problems if "`" in p}
        section = SECTION_OF.get(group)
        fresh = _builder(cls, cfg[section]) if section is not None else None
        if group == "drat.envs":
            problems += [p for p in family_problems(obj) if not _about(p, failed)]
        elif group == "drat.targets" and fresh is not None:
            problems += [p for p in target_problems(fresh()) if not _about(p, failed)]
            problems += state_problems(obj, "target", fresh)
        elif group == "drat.relabelers":
            problems += state_problems(obj, "relabel", fresh)
        ep = discovery.entry_point(group, name)
        dist, version = discovery._dist_of(ep)
        out += [f"{discovery._kind(group)} {name!r} ({dist} {version}): {p}" for p in problems]
    return out


def _builder(cls: type, node: Any) -> Callable[[], Any]:
    return lambda: cls(node)


def refusal(problems: list[str]) -> str:
    """The one-paragraph error of a run whose plugins fail their checks."""
    names = sorted({p.split("'")[1] for p in problems if "'" in p})
    return (
        "the plugins of this run do not meet drat's plugin protocols (drat_cli.api), so "
        f"nothing was written: {'; '.join(p.rstrip('.') for p in problems)}. "
        f"`drat check {' '.join(names)}` checks them on their own."
    )


def composition_problems(classes: dict[str, tuple[str, str, Any]]) -> list[str]:
    """`class_problems` of the plugins a config is composed of: {section: (group, name,
    class)}; each problem prefixed with its plugin."""
    out = []
    for group, name, cls in classes.values():
        ep = discovery.entry_point(group, name)
        dist, version = discovery._dist_of(ep)
        label = f"{discovery._kind(group)} {name!r} ({dist} {version})"
        out += [f"{label}: {p}" for p in class_problems(group, cls)]
    return out
