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
- `check_config`: a plugin config against the `RANGES` its `Config` declares, for a
  relabeler or value target built directly (`Target(cfg)`), not from a composed config.

What a base is built from (docs/plugins.md, "A base", walks through the example plugin's
`sac` base, which imports nothing else of drat):

- `SampleTransfer` / `TransferSettings`: DRaT's sample transfer behind four calls, and its
  settings, the run config's `transfer:` section (`TransferSettings.from_config(cfg.transfer)`;
  a base with other defaults for them declares its `transfer_defaults`).
- `TaskBuffers` / `transition_fields`: the one trajectory store a base keeps and hands to
  the transfer component (relabelers read it as an `EpisodeStore`).
- `WindowCritic`, `WindowValues`, `TransferRows`: the view of its critic a base lends the
  transfer component and the critic rows it gets back.
- `random_streams`, `streams_state`, `load_streams_state`: a base's two random streams
  from `run.seed`, and their state in a checkpoint (what the built-in bases use).
- `evaluation_tasks`, `evaluation_generator`, `evaluation_result`: the tasks an evaluation
  of a split runs on, the generator it samples from, and the dict `evaluate` returns.
- `resolve_device`, `to_device`, `randn_like_on`: `run.device` and reproducible draws.

The reference section of docs/plugins.md is generated from the docstrings of every name
in `__all__` (`python -m drat_cli.plugin_docs`); a test keeps the two equal.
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
from drat_cli.bases.common import (
    evaluation_generator,
    evaluation_result,
    evaluation_tasks,
    load_streams_state,
    random_streams,
    streams_state,
)
from drat_cli.buffers import TaskBuffers, transition_fields
from drat_cli.device import randn_like_on, resolve_device, to_device
from drat_cli.envs.common import FamilyConfig, TaskFamilyBase, XYGoalRewards
from drat_cli.envs.mujoco_family import MujocoFamilyConfig, MujocoTaskFamily
from drat_cli.ranges import check_config
from drat_cli.relabel.episodes import (
    RelabelerDefaults,
    dense_rewards,
    reward_matrix,
    step_rewards,
    transfer_batch,
)
from drat_cli.targets.estimators import PreparedWindows
from drat_cli.targets.td import UnweightedTarget
from drat_cli.transfer import SampleTransfer, TransferSettings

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
    "check_config",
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
    "SampleTransfer",
    "TransferSettings",
    "TaskBuffers",
    "transition_fields",
    "random_streams",
    "streams_state",
    "load_streams_state",
    "evaluation_tasks",
    "evaluation_generator",
    "evaluation_result",
    "dense_rewards",
    "reward_matrix",
    "step_rewards",
    "transfer_batch",
    "resolve_device",
    "to_device",
    "randn_like_on",
]

# the names above that are values, not classes or functions, and so carry no docstring of
# their own: their documentation (docs/plugins.md's reference section reads it)
VALUE_DOCS: dict[str, str] = {
    "PLUGIN_GROUPS": (
        "`tuple[str, ...]`: the five entry-point groups drat discovers plugins in, "
        "`drat.envs`, `drat.backends`, `drat.bases`, `drat.relabelers` and `drat.targets`. "
        "An entry point in any other `drat.*` group is never read (drat warns about it)."
    ),
    "Batch": (
        "`dict[str, torch.Tensor]`: a meta-batch as a base draws it, named fields "
        "`[n_slots, n, ...]` (obs, action, reward, next_obs, terminal, ...); what "
        "`Relabeler.transform_batch` rewrites in place (HINDSIGHT relabelers)."
    ),
}

# what the reference says of a name beyond its own docstring (where that docstring lives in
# a module whose text is the transfer component's own)
NOTES: dict[str, str] = {
    "SampleTransfer": """How a base uses it (the example plugin's `sac` base does exactly this):

- build it once: `SampleTransfer(relabeler, target, family,
  TransferSettings.from_config(cfg.transfer), generator, device)`, `generator` the base's CPU
  `torch.Generator`, `device` its networks' (`resolve_device(cfg.run.device)`);
- after the initial collection: `initial_collection_done(store)`;
- every iteration, after collecting: `prepare(store, critic, rng, generator)`, with the
  base's `TaskBuffers` and `WindowCritic` (returns progress metrics: p_ψ's fit,
  `transfer/trajectories`);
- every gradient step: `transform_batch(context, batch, rng, generator)` on the freshly
  drawn meta-batch (a no-op but for HINDSIGHT relabelers), then
  `critic_rows(slot_tasks[S], z[S, latent], critic, rng)`, a `TransferRows` (or None)
  on `device` whose rows join the critic loss of slot `rows.slot` with fixed targets
  `rows.target` (in the critic's units: `reward_scale` applied);
- at the end of the iteration: `end_iteration(critic, rng)` (ρ_l, the target's
  diagnostics, value errors; progress metrics);
- `state_dict()` / `load_state_dict(state)` in the base's own, for an exact resume.""",
}
