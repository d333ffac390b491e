"""The sample transfer's own settings: the run config's `transfer:` section.

`TransferSettings` is both the section's `Config` (its keys, their defaults and their
`RANGES`, written once, here) and what `SampleTransfer` is built with. Every base that runs
the sample transfer reads the same section; a base whose transfer needs other defaults
declares them as its `transfer_defaults` (`drat_cli.api.Base`), which composition lays
over these before any YAML. Imports no torch (config composition reads it).

Before the section existed, these settings were `base:` keys of each base that ran the
transfer (`base.transfer_batch_size`, `base.dynamics_hidden`, ...). `BASE_KEYS` maps those
names to today's: saved configs, checkpoints and command lines that still use them are
read as `transfer:` keys (drat_cli.compose, with a one-line notice).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar


@dataclass
class TransferSettings:
    """Keys under `transfer:`: DRaT's sample transfer's own settings (`SampleTransfer`).

    Build them from a run config with `TransferSettings.from_config(cfg.transfer)`."""

    batch_size: int = 64  # transferred (valid) rows per meta-batch slot, every target
    # where transferred windows start (transfer.windows.sample_budget_windows): steps (every
    # step index equally likely to be a transferred row) | inside (windows fit inside their
    # trajectory: the steps near its ends are under-covered; `drat-paper` keeps it on pearl)
    window_starts: str = "steps"
    dynamics_hidden: list[int] = field(default_factory=lambda: [128, 128])  # p_ψ's layers
    dynamics_train_steps: int = 100  # Adam steps per iteration on each task's own buffer (most)
    dynamics_batch_size: int = 128  # transitions per task per step
    dynamics_shared: bool = False  # one network conditioned on the task (paper Sec. 6)
    # early stopping of p_ψ on each task's newest 10 % (held out): the held-out NLL every
    # dynamics_eval_every steps, each member keeps its best parameters, and training stops
    # after dynamics_patience evaluations without any member improving
    dynamics_eval_every: int = 10
    dynamics_patience: int = 3  # 0: no early stopping, dynamics_train_steps steps
    value_error_rows: int = 64  # transferred trajectories the value errors are measured on

    # valid values, checked by drat_cli.ranges.check_ranges before anything is built
    RANGES: ClassVar[dict[str, str]] = {
        "batch_size": ">= 0",
        "window_starts": "{steps, inside}",
        "dynamics_hidden": ">= 1",
        "dynamics_train_steps": ">= 0",
        "dynamics_batch_size": ">= 1",
        "dynamics_eval_every": ">= 1",
        "dynamics_patience": ">= 0",
        "value_error_rows": ">= 1",
    }
    # the `base:` keys these settings were before the `transfer:` section: old name -> new
    BASE_KEYS: ClassVar[dict[str, str]] = {
        "transfer_batch_size": "batch_size",
        "transfer_window_starts": "window_starts",
        "dynamics_hidden": "dynamics_hidden",
        "dynamics_train_steps": "dynamics_train_steps",
        "dynamics_batch_size": "dynamics_batch_size",
        "dynamics_shared": "dynamics_shared",
        "dynamics_eval_every": "dynamics_eval_every",
        "dynamics_patience": "dynamics_patience",
    }

    @classmethod
    def from_config(cls, c: Any) -> TransferSettings:
        """The settings from the run config's `transfer:` section (`cfg.transfer`). A plugin
        section (one with a `name`: a base whose own Config still declares these settings,
        as bases did before the `transfer:` section) is read by their old names
        (`BASE_KEYS`), each one it lacks at its default."""
        values = default_values()
        if hasattr(c, "name"):
            values.update({new: getattr(c, old, values[new]) for old, new in cls.BASE_KEYS.items()})
        else:
            values = {name: getattr(c, name) for name in values}
        casts = {"int": int, "str": str, "bool": bool}
        for f in fields(cls):
            if f.type in casts:
                values[f.name] = casts[str(f.type)](values[f.name])
        values["dynamics_hidden"] = [int(h) for h in values["dynamics_hidden"]]
        return cls(**values)


def default_values(overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Every `transfer:` key at its default, with a base's `transfer_defaults` over them."""
    default = TransferSettings()
    out = {f.name: getattr(default, f.name) for f in fields(default)}
    unknown = sorted(set(overrides or {}) - set(out))
    if unknown:
        raise KeyError(", ".join(unknown))
    out.update(overrides or {})
    return out
