"""The plugins of one run, built from its config: family, backend, relabeler, target, base.

`build` instantiates the plugins a config names (through their entry points), checks the
family/backend pairing, refuses sizes the machine cannot hold (drat_cli.preflight) and,
unless told not to, checks each built plugin against its protocol (`drat check`'s checks)
before the base is built on them. The training loop (drat_cli.train), `drat eval`,
`drat estimate` and the benchmarks build their runs here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig

from drat_cli import api, checkpoint, discovery, preflight
from drat_cli.config import ConfigError


@dataclass
class Components:
    """The plugins of one run, built from its config (`build`)."""

    family: api.TaskFamily
    backend: api.Backend
    relabeler: api.Relabeler
    target: api.ValueTarget
    base: api.Base
    cfg: DictConfig  # the config they were built from
    notices: list[str] = field(default_factory=list)  # printed before a run starts


def build(cfg: DictConfig, check: bool = True) -> Components:
    """Instantiate the plugins a config names, checking the family/backend pairing and,
    with `check`, each plugin against its protocol (drat check's checks) before the base
    is built on them: a plugin that would fail inside a run is refused here."""
    try:
        family = construct("envs", cfg.env.name, cfg.env)
        backend_name = cfg.env.backend or family.backends[0]
        if backend_name not in family.backends:
            discovery.entry_point("backends", backend_name)  # unknown names get the usual error
            raise ConfigError(
                f"env {family.name!r} does not run on backend {backend_name!r}; "
                f"its backends: {', '.join(family.backends)}."
            )
        backend = construct("backends", backend_name)
        notices = preflight_checks(cfg, family)  # before any network or buffer exists
        relabeler = construct("relabelers", cfg.relabel.name, cfg.relabel)
        relabeler.check_family(family)
        target = construct("targets", cfg.target.name, cfg.target)
        parts = [
            ("drat.envs", str(cfg.env.name), family),
            ("drat.backends", str(backend_name), backend),
            ("drat.relabelers", str(cfg.relabel.name), relabeler),
            ("drat.targets", str(cfg.target.name), target),
        ]
        if check:
            refuse_problems(cfg, parts)
        base = construct("bases", cfg.base.name, cfg, family, backend, relabeler, target)
        if check:
            refuse_problems(cfg, [("drat.bases", str(cfg.base.name), base)])
    except discovery.PluginError as exc:
        raise ConfigError(str(exc)) from None
    except ValueError as exc:  # plugins reject bad config values with ValueError
        raise ConfigError(str(exc)) from None
    return Components(family, backend, relabeler, target, base, cfg, notices)


def preflight_checks(cfg: DictConfig, family: Any) -> list[str]:
    """Refuse sizes this machine cannot hold (drat_cli.preflight), and the notices a run
    of `cfg` prints first (a meta-batch larger than the train tasks)."""
    base_cls = discovery.load("bases", str(cfg.base.name))
    preflight.check_memory(
        cfg,
        int(family.obs_dim),
        int(family.action_dim),
        int(family.max_path_length),
        getattr(base_cls, "Config", None),
        transfer_defaults=api.optional_member(base_cls, api.Base, "transfer_defaults"),
    )
    with_replacement = bool(api.optional_member(base_cls, api.Base, "draws_tasks_with_replacement"))
    notice = preflight.check_meta_batch(cfg, len(family.train_ids), with_replacement)
    return [notice] if notice else []


def construct(group: str, name: str, *args: Any) -> Any:
    """A plugin built from `args`; a third-party plugin's own failure (not a ValueError,
    the way plugins reject config values) becomes a PluginError naming it."""
    cls = discovery.load(group, name)
    try:
        return cls(*args)
    except ValueError:
        raise
    except Exception as exc:
        ep = discovery.entry_point(group, name)
        if discovery.is_builtin(ep):
            raise
        dist, version = discovery._dist_of(ep)
        first = checkpoint.plain_text(str(exc)).strip().splitlines()
        raise discovery.PluginError(
            f"{discovery._kind(discovery.normalise_group(group))} {name!r} ({dist} {version}) "
            f"failed to build from its config: {type(exc).__name__}: {first[0] if first else ''}"
            f"; `drat check {name}` checks it on its own."
        ) from None


def refuse_problems(cfg: DictConfig, parts: list[tuple[str, str, Any]]) -> None:
    """A PluginError when built plugins fail drat check's checks."""
    from drat_cli.plugin_checks import refusal, run_problems

    problems = run_problems(cfg, parts)
    if problems:
        raise discovery.PluginError(refusal(problems))
