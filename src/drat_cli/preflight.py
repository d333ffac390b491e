"""Checks of a config against this machine, made before anything is allocated or written.

A size that cannot fit (a batch of 10¹¹ rows, a 2·10⁶-unit layer) would otherwise fail
deep inside torch's allocator, after the run directory exists, with a long traceback.
`check_memory` estimates from the config alone what the networks (with gradients and
Adam's moments), the batches (their rows and the activations the networks keep for the
backward pass) and the replay (every transition a run stores) need, and refuses a run
whose estimate exceeds the memory the machine has available, naming the key that makes
the difference. The estimate reads the base's keys by their common names (`net_size`,
`hidden_sizes`, `batch_size`, ...), so it covers pearl, maml and mql, and any plugin base
that uses those names, and the `transfer:` section's (p_ψ, the transferred rows) where
the base runs the sample transfer; it is an order of magnitude, meant to catch sizes that
cannot fit, never to refuse one that can (docs/running.md).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from types import MappingProxyType
from typing import Any

from drat_cli.config import ConfigError
from drat_cli.transfer.settings import default_values

FLOAT = 4  # bytes of a float32
PARAM_COPIES = 4  # a parameter, its gradient and Adam's two moments
# networks of each width key: pearl's Q1, Q2, V, target V and policy; mql's actor, two
# critics and their targets; one encoder; one context GRU
NETS_OF = {"net_size": 5, "hidden_sizes": 6, "encoder_hidden": 1, "context_hidden": 2}
ACTIVATION_COPIES = 3  # the forward activations kept, their gradients, one temporary
ROW_FLOATS_EXTRA = 8  # reward, done, step index, trajectory id, log-prob and the like


def _get(section: Any, key: str, default: Any = None) -> Any:
    try:
        value = section.get(key, default)
    except AttributeError:
        return default
    return default if value is None else value


def _widths(base: Any, key: str) -> list[int]:
    value = _get(base, key)
    if value is None:
        return []
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        depth = int(_get(base, "net_depth", 3)) if key == "net_size" else 1
        return [int(value)] * max(1, depth)
    try:
        return [int(v) for v in value]
    except (TypeError, ValueError):
        return []


def _mlp_params(n_in: int, widths: list[int], n_out: int) -> float:
    sizes = [n_in, *widths, n_out]
    return float(sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True)))


def estimate(
    cfg: Any, obs_dim: int, action_dim: int, horizon: int, transfer: bool = True
) -> dict[str, float]:
    """Bytes by part (`networks`, `batches`, `replay`) a run of `cfg` needs, roughly
    (`transfer`: with the sample transfer's p_ψ and transferred rows, `cfg.transfer`)."""
    base, run, env = cfg.base, cfg.run, cfg.env
    moved = _get(cfg, "transfer") if transfer else None
    n_train = max(1, int(_get(env, "n_train_tasks", 1)))
    latent = int(_get(base, "latent_dim", 0))
    n_in = obs_dim + action_dim + latent
    params = 0.0
    widest = 1
    layers = 0
    for key, nets in NETS_OF.items():
        widths = _widths(base, key)
        if not widths:
            continue
        if key == "context_hidden":  # a GRU: three gates over (input, state)
            h = widths[0]
            params += nets * 3.0 * h * (h + n_in + 1)
        else:
            params += nets * _mlp_params(n_in, widths, max(obs_dim, 2 * latent, 1))
        widest = max(widest, *widths)
        layers = max(layers, len(widths))
    dyn = _widths(moved, "dynamics_hidden")
    if dyn:  # one member per train task
        params += n_train * _mlp_params(obs_dim + action_dim, dyn, 2 * obs_dim)
    row_floats = 2 * obs_dim + action_dim + ROW_FLOATS_EXTRA
    meta = int(_get(base, "meta_batch", 1))
    per_task = (
        int(_get(base, "batch_size", 0))
        + int(_get(base, "embedding_batch_size", 0))
        + int(_get(moved, "batch_size", 0))
    ) * int(_get(base, "sample_mult", 1))
    per_task += int(_get(base, "rollouts_per_task", 0)) * horizon
    rows = float(meta) * per_task
    dyn_rows = float(n_train) * int(_get(moved, "dynamics_batch_size", 0))
    nets = max(NETS_OF.values())
    batches = rows * row_floats * FLOAT + ACTIVATION_COPIES * FLOAT * (
        rows * widest * max(1, layers) * nets + dyn_rows * max(dyn or [1]) * max(1, len(dyn))
    )
    per_iteration = int(_get(base, "num_tasks_sample", 0)) * (
        int(_get(base, "num_steps_prior", 0))
        + int(_get(base, "num_steps_posterior", 0))
        + int(_get(base, "num_extra_rl_steps_posterior", 0))
    )
    if per_iteration == 0 and _get(base, "num_tasks_sample") is not None:
        per_iteration = int(_get(base, "num_tasks_sample", 0)) * horizon  # whole episodes
    stored = n_train * float(_get(base, "num_initial_steps", 0))
    stored += float(_get(run, "iterations", 0)) * per_iteration
    capacity = _get(base, "replay_buffer_size")
    if capacity is not None:
        stored = min(stored, n_train * float(capacity))
    replay = 2 * stored * row_floats * FLOAT  # the RL and the encoder buffers
    return {"networks": params * PARAM_COPIES * FLOAT, "batches": batches, "replay": replay}


def available_memory() -> int | None:
    """Bytes this machine can still give a process (Linux MemAvailable), None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _size(n: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n / 1e3:.1f} kB"


def _defaults(config_cls: type | None) -> dict[str, Any]:
    """The base Config's default values (none when it cannot be built without arguments)."""
    if config_cls is None or not is_dataclass(config_cls):
        return {}
    try:
        default = config_cls()
    except TypeError:
        return {}
    return {f.name: getattr(default, f.name) for f in fields(default)}


def check_memory(
    cfg: Any,
    obs_dim: int,
    action_dim: int,
    horizon: int,
    base_config: type | None = None,
    available: int | None = None,
    transfer_defaults: Mapping[str, Any] | None = MappingProxyType({}),
) -> None:
    """Refuse (ConfigError) a config whose estimate exceeds the memory available, naming
    the key whose default value would shrink the estimate most (`base_config`: the base's
    Config dataclass, for its defaults; `transfer_defaults`: the base's own, as
    `Base.transfer_defaults` declares them, None for a base without the sample transfer)."""
    have = available_memory() if available is None else available
    if have is None:
        return
    transfer = transfer_defaults is not None
    parts = estimate(cfg, obs_dim, action_dim, horizon, transfer)
    total = sum(parts.values())
    if total <= have:
        return
    defaults = [("base", k, v) for k, v in _defaults(base_config).items()]
    if transfer_defaults is not None:
        defaults += [("transfer", k, v) for k, v in default_values(transfer_defaults).items()]
    culprit, smallest = None, total
    for section, key, default in defaults:
        value = _get(cfg[section], key)
        if value is None or value == default or isinstance(value, (str, bool)):
            continue
        trial = cfg.copy()
        trial[section][key] = default
        less = sum(estimate(trial, obs_dim, action_dim, horizon, transfer).values())
        if less < smallest:
            culprit, smallest = (section, key, default), less
    part = max(parts, key=lambda k: parts[k])
    if culprit is not None:
        section, key, default = culprit
        blame = (
            f"{section}.{key}={_get(cfg[section], key)} makes the difference (at its default, "
            f"{default!r}, the estimate is {_size(smallest)})"
        )
    else:
        blame = f"most of it is the {part}"
    raise ConfigError(
        f"this run would need about {_size(total)} of memory ({part}: {_size(parts[part])}), "
        f"more than the {_size(have)} this machine has available: {blame}. Lower it; nothing "
        "was allocated or written."
    )


def check_meta_batch(cfg: Any, n_train: int, draws_with_replacement: bool) -> str | None:
    """A notice when `base.meta_batch` exceeds the train tasks: PEARL's code draws a
    gradient step's tasks with replacement (tasks then repeat within a step); a base that
    draws without replacement uses every train task once."""
    meta = _get(cfg.base, "meta_batch")
    if meta is None or int(meta) <= n_train:
        return None
    if draws_with_replacement:
        return (
            f"base.meta_batch={meta} exceeds the {n_train} train tasks: as in PEARL's code, "
            "each gradient step draws its tasks with replacement, so tasks repeat within a "
            f"step (about {math.ceil(int(meta) / n_train)} times each)."
        )
    return (
        f"base.meta_batch={meta} exceeds the {n_train} train tasks: each iteration uses every "
        f"train task once ({n_train} tasks)."
    )
