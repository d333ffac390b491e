"""The small protocols every component meets through.

No component imports another component's concrete class: a base sees a `TaskFamily`, a
`VecEnv` made by a `Backend`, a `Relabeler` and a `ValueTarget`, nothing more. Every plugin
class carries a `Config` dataclass holding its defaults; the config layer builds the
plugin's section of the run config from it.

Every member a component uses of another is declared in one of three modules, by layer,
with its type and contract, and re-exported here:

- `drat_cli.api_families`: task families (`TaskSet`, `StepOut`, `TaskFamily`, `GoalFamily`,
  `AnalyticFamily`, `MujocoFamily`), simulators (`VecEnv`, `Backend`) and the trajectory
  store (`Episodes`, `EpisodeStore`);
- `drat_cli.api_transfer`: the sample transfer (`TransferBatch`, `TransferMode`,
  `Relabeler`, `TransferWindows`, `TargetOutput`, `DynamicsModel`, `ValueTarget`,
  `CriticView`, `WindowCritic`, `WindowValues`, `TransferRows`);
- `drat_cli.api_bases`: the meta-RL learner (`Base`).

`drat check` checks a plugin against these protocols (members, types, signatures), and
mypy checks every built-in against them (each plugin module ends with a `_: type[...]`
line). A member declared with a value (`needs_classifier: bool = False`) is optional: a
plugin may leave it out, and drat then reads the value declared here (`optional_member`).
How drat builds each kind of plugin:

- a family: `Family(cfg)` with its `env:` section, an omegaconf DictConfig with the keys of
  its `Config` (read them as attributes: `cfg.n_train_tasks`), and `Family()` with no
  argument (then it uses its `Config` defaults: `drat envs show` builds it that way);
  its `Config` must have the keys of `FamilyConfig` (subclass it);
- a backend: `Backend()`, no argument;
- a relabeler or value target: `Relabeler(cfg)` / `ValueTarget(cfg)` with its `relabel:`
  / `target:` section (a DictConfig), and with no argument in tests;
- a base: `Base(cfg, family, backend, relabeler, target)`, `cfg` the whole run config.

Every `Config` has a `name: str` key (drat sets it to the name the plugin was chosen by).
The classes and helpers a plugin may build on are exported, as public API, from
`drat_cli.plugin`.

Array conventions: environments and reward functions speak numpy (float64 states and
observations, float32 is accepted); learners speak torch. Actions are always normalised to
[-1, 1] per dimension; a family scales them to its actuators.
"""

from __future__ import annotations

import inspect
from typing import Any

from drat_cli.api_bases import Base
from drat_cli.api_families import (
    AnalyticFamily,
    Backend,
    Episodes,
    EpisodeStore,
    GoalFamily,
    MujocoFamily,
    StepOut,
    TaskFamily,
    TaskSet,
    VecEnv,
)
from drat_cli.api_transfer import (
    TENSOR_FIELDS,
    Batch,
    CriticView,
    DynamicsModel,
    Relabeler,
    TargetOutput,
    TransferBatch,
    TransferMode,
    TransferRows,
    TransferWindows,
    ValueTarget,
    WindowCritic,
    WindowValues,
)

__all__ = [
    "PLUGIN_GROUPS",
    "optional_members",
    "optional_member",
    # drat_cli.api_families
    "TaskSet",
    "StepOut",
    "TaskFamily",
    "GoalFamily",
    "AnalyticFamily",
    "MujocoFamily",
    "VecEnv",
    "Backend",
    "Episodes",
    "EpisodeStore",
    # drat_cli.api_transfer
    "TransferBatch",
    "TENSOR_FIELDS",
    "CriticView",
    "TransferMode",
    "Batch",
    "Relabeler",
    "TransferWindows",
    "TargetOutput",
    "DynamicsModel",
    "ValueTarget",
    "WindowValues",
    "WindowCritic",
    "TransferRows",
    # drat_cli.api_bases
    "Base",
]

PLUGIN_GROUPS: tuple[str, ...] = (
    "drat.envs",
    "drat.backends",
    "drat.bases",
    "drat.relabelers",
    "drat.targets",
)


def optional_members(proto: type) -> dict[str, Any]:
    """The optional members of a protocol (those declared with a value) and their values."""
    out: dict[str, Any] = {}
    for klass in reversed(proto.__mro__):
        if getattr(klass, "_is_protocol", False) and klass.__module__ != "typing":
            own = vars(klass)
            out.update({n: own[n] for n in inspect.get_annotations(klass) if n in own})
    return out


def optional_member(obj: object, proto: type, name: str) -> Any:
    """`obj.name`, or the value `proto` declares for that optional member where `obj` (a
    plugin, or its class) leaves it out. `name` must be one of `proto`'s optional members."""
    return getattr(obj, name, optional_members(proto)[name])
