"""The public API for plugin authors: everything a plugin may import from drat, in one place.

A plugin that imports only from this module keeps working across drat releases that keep
its names; anything else under `drat_cli` is internal and may change. The protocols (what
drat calls on each kind of plugin, with a contract per member) are in `drat_cli.api` and
re-exported here; `drat check NAME` checks a plugin against them.

Building blocks a plugin may subclass or call:

- `FamilyConfig`: the keys every family has (`name`, `backend`, `n_train_tasks`,
  `n_test_tasks`, `task_seed`); a family's `Config` must subclass it.
- `TaskFamilyBase`: the seeded, disjoint train/test split, `goal_of`, `split_ids`, a
  never-terminating `terminated` and a default `describe`; define `sample_task_set` and
  `reward`.
- `XYGoalRewards`: a mixin for families whose goal is a position in the plane; define
  `reward_for_goals` and hindsight relabelers (HTR) work on the family.
- `MujocoTaskFamily` / `MujocoFamilyConfig`: a family from an MJCF model on the `mujoco`
  and `dm-control` backends (MuJoCo is imported when such a family is built).
- `RelabelerDefaults`: no-op `check_family`, `transform_batch`, `state_dict` and
  `load_state_dict` for a relabeler that needs none of them.
- `step_rewards`, `reward_matrix`, `dense_rewards`, `transfer_batch`: the vectorised
  relabelling helpers the built-in relabelers use.
- `PreparedWindows`: a value target's view of `TransferWindows` with masks applied.
- `UnweightedTarget`: a value target's members when it has no dynamics weight and no state.
"""

from __future__ import annotations

from drat_cli.api import (
    PLUGIN_GROUPS,
    AnalyticFamily,
    Backend,
    Base,
    Batch,
    CriticView,
    DynamicsModel,
    Episodes,
    EpisodeStore,
    GoalFamily,
    MujocoFamily,
    Relabeler,
    StepOut,
    TargetOutput,
    TaskFamily,
    TaskSet,
    TransferBatch,
    TransferMode,
    TransferRows,
    TransferWindows,
    ValueTarget,
    VecEnv,
    WindowCritic,
    WindowValues,
)
from drat_cli.envs.common import FamilyConfig, TaskFamilyBase, XYGoalRewards
from drat_cli.envs.mujoco_family import MujocoFamilyConfig, MujocoTaskFamily
from drat_cli.relabel.episodes import (
    RelabelerDefaults,
    dense_rewards,
    reward_matrix,
    step_rewards,
    transfer_batch,
)
from drat_cli.targets.estimators import PreparedWindows
from drat_cli.targets.td import UnweightedTarget

__all__ = [
    "PLUGIN_GROUPS",
    "AnalyticFamily",
    "Backend",
    "Base",
    "Batch",
    "CriticView",
    "DynamicsModel",
    "Episodes",
    "EpisodeStore",
    "FamilyConfig",
    "GoalFamily",
    "MujocoFamily",
    "MujocoFamilyConfig",
    "MujocoTaskFamily",
    "PreparedWindows",
    "UnweightedTarget",
    "Relabeler",
    "RelabelerDefaults",
    "StepOut",
    "TargetOutput",
    "TaskFamily",
    "TaskFamilyBase",
    "TaskSet",
    "TransferBatch",
    "TransferMode",
    "TransferRows",
    "TransferWindows",
    "ValueTarget",
    "VecEnv",
    "WindowCritic",
    "WindowValues",
    "XYGoalRewards",
    "dense_rewards",
    "reward_matrix",
    "step_rewards",
    "transfer_batch",
]
