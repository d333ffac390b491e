"""The protocols of the environment side: task families, backends and the trajectory store.

`TaskSet` and `TaskFamily` (with `GoalFamily`, and `AnalyticFamily` / `MujocoFamily`, what
the backends call), `VecEnv` and `Backend` (the simulators), `Episodes` and `EpisodeStore`
(the one trajectory store as relabelers read it). Re-exported by `drat_cli.api`, whose
docstring says how drat builds each kind of plugin; plugins import them from
`drat_cli.plugin`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class TaskSet:
    """All tasks of a family as arrays, so rewards and dynamics vectorise over tasks.

    `goals[k]` is task k's goal (shape `[n, goal_dim]`, goal_dim 0 when the family has none);
    `params[name][k]` is task k's multiplier array for a physics field such as `body_mass`
    (each `[n, ...]`, the field's shape per task; empty dict when dynamics do not vary).
    Task ids index these arrays: train and test tasks together, `len(task_set)` = n. A
    family's `sample_task_set(n, rng)` returns one and `family.tasks` holds it; a
    reward indexes it with task ids of any shape (`goals[task_ids]`).
    """

    goals: np.ndarray
    params: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.goals.shape[0])


@dataclass
class StepOut:
    """What one batched step returns; every array has the slot dimension first."""

    obs: np.ndarray  # [n, obs_dim]
    state: np.ndarray  # [n, state_dim] the quantities the reward function reads
    reward: np.ndarray  # [n] the family's reward (sparse in sparse families)
    dense_reward: np.ndarray  # [n] the dense shaping reward (equals reward in dense families)
    terminated: np.ndarray  # [n] bool


@runtime_checkable
class TaskFamily(Protocol):
    """A distribution of tasks: goals and physics parameters, rewards, terminations.

    Backend-free: simulators live in backends. Task ids `0..n_train-1` are the train
    tasks, `n_train..n_train+n_test-1` the test tasks (disjoint, from `task_seed`).
    """

    Config: ClassVar[type[Any]]  # a dataclass with FamilyConfig's keys (subclass it)
    name: str  # the family's registered name
    obs_dim: int  # size of the observation the policy sees
    state_dim: int  # size of the state `reward` and `terminated` read (StepOut.state)
    action_dim: int  # size of the action, each element in [-1, 1]
    max_path_length: int  # T: steps per episode (episodes end early only on `terminated`)
    sparse: bool  # True when `reward` is sparse and `reward(..., dense=True)` differs
    shared_reward: bool  # True when tasks differ only in dynamics
    backends: tuple[str, ...]  # supported backend names; the first is the default
    tasks: TaskSet  # every task, train and test, as arrays indexed by task id
    train_ids: np.ndarray  # [n_train] int ids of the train tasks
    test_ids: np.ndarray  # [n_test] int ids of the test tasks (disjoint from train_ids)

    def reward(
        self,
        task_ids: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        """Reward `[...]` of task(s) `task_ids` (broadcast against `state.shape[:-1]`) for
        transitions `[..., state_dim]`; `dense=True` asks for the dense shaping reward
        (the same as the reward in dense families). Relabelers call it with task ids
        `[K, 1, 1]` against states `[1, M, T, state_dim]`."""
        ...

    def terminated(self, next_state: np.ndarray) -> np.ndarray:
        """Termination flags for states `[..., state_dim]` (all False where tasks never end)."""
        ...

    def describe(self) -> dict[str, Any]:
        """Human-readable facts for `drat envs show`: sizes, horizon, varying parameters, reward."""
        ...


@runtime_checkable
class GoalFamily(TaskFamily, Protocol):
    """A family whose tasks are goals (goal_dim > 0): what hindsight relabelling (HTR) needs."""

    def reward_for_goals(
        self,
        goals: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        """Reward under the goals `[..., G]` (broadcast against the transitions)."""
        ...

    def goal_from_state(self, state: np.ndarray) -> np.ndarray:
        """`[..., G]` the goal a state `[..., state_dim]` achieves."""
        ...


@runtime_checkable
class AnalyticFamily(TaskFamily, Protocol):
    """What the `analytic` backend calls: closed-form dynamics as numpy functions."""

    def initial_state(self, task_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """`[len(task_ids), state_dim]` start states of fresh episodes of these tasks."""
        ...

    def analytic_step(
        self, task_ids: np.ndarray, state: np.ndarray, action: np.ndarray
    ) -> np.ndarray:
        """`[n, state_dim]` next states of `state[n]` under `action[n]` in tasks `task_ids[n]`."""
        ...

    def observe(self, state: np.ndarray) -> np.ndarray:
        """`[n, obs_dim]` the observations of states `[n, state_dim]`."""
        ...


@runtime_checkable
class MujocoFamily(TaskFamily, Protocol):
    """What the `mujoco` and `dm-control` backends call (`drat_cli.envs.mujoco_family.
    MujocoTaskFamily` implements it from an MJCF model; its state is qpos then qvel)."""

    frame_skip: int  # simulator steps per environment step
    n_obs_extra: int  # size of the extra per-step readings `obs_extra` writes (0: none)
    nominal: Any  # the nominal model values the task multipliers scale (rand_params)
    nq: int  # qpos size
    nv: int  # qvel size

    def model_xml(self) -> str:
        """The MJCF text of the nominal model."""
        ...

    def model_assets(self) -> dict[str, bytes]:
        """Files the MJCF refers to, by name (meshes); empty when none."""
        ...

    def task_params(self, task_id: int) -> dict[str, np.ndarray]:
        """Task `task_id`'s multipliers per physics field (`TaskSet.params`)."""
        ...

    def action_to_ctrl(self, action: np.ndarray) -> np.ndarray:
        """`[n, nu]` actuator controls for actions `[n, action_dim]` in [-1, 1]."""
        ...

    def initial_qpos_qvel(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """`n` start configurations: qpos `[n, nq]` and qvel `[n, nv]`."""
        ...

    def obs_extra(self, model: Any, data: Any, out: np.ndarray) -> None:
        """Write the extra readings (`n_obs_extra` of them) of one simulator into `out`."""
        ...

    def observe(self, state: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """`[n, obs_dim]` observations of states `[n, state_dim]` with their extra readings."""
        ...


@runtime_checkable
class VecEnv(Protocol):
    """`n` environment slots stepped together; each slot runs one task at a time."""

    n: int
    task_ids: np.ndarray

    def set_tasks(self, task_ids: np.ndarray) -> None:
        """Assign one task per slot (physics and goal); takes effect from the next reset."""
        ...

    def reset(
        self, rng: np.random.Generator, slots: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reset the given slots (all by default); return `(obs[n], state[n])` for all slots."""
        ...

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepOut:
        """Step every slot with `actions[n, action_dim]` in [-1, 1]. With `active[n]` (bool),
        a simulator may leave the other slots where they are (their outputs are then
        meaningless): a caller whose slots have finished need not pay for them."""
        ...


@runtime_checkable
class Backend(Protocol):
    """A simulator that builds batched environments for a family. Built with no argument."""

    Config: ClassVar[type[Any]]  # a dataclass (no keys today: backends take no settings)
    name: str  # the backend's registered name
    # optional: the protocol (such as `AnalyticFamily`) a family must implement to run here;
    # `drat check` checks every family against the protocols of the backends it lists
    family_protocol: ClassVar[type | None] = None

    def make(self, family: TaskFamily, n_slots: int) -> VecEnv:
        """`n_slots` environments of `family` stepped together (raise ValueError when the
        family cannot run here)."""
        ...


# -- the one trajectory store -------------------------------------------------------------
@dataclass
class Episodes:
    """Whole trajectories read from the store, zero-padded to `T` steps.

    `data[name]` is `[M, T, ...]` (numpy, the buffer's dtypes), `valid[M, T]` marks the steps
    that exist (a prefix of each row), `length[M]` their count, `source[M]` the task each was
    collected on and `seq[M]` its episode id (ids grow with arrival: larger is more recent).
    """

    # name -> [M, T, ...]: the stored fields asked for (`transition_fields`: obs, action,
    # pre_tanh_action, next_obs, state, next_state, reward, dense_reward, terminal,
    # behaviour_logp), zero on padded steps; rewards are those of the episode's own task
    data: dict[str, np.ndarray]
    valid: np.ndarray  # [M, T] bool, the steps that exist
    length: np.ndarray  # [M] int64, valid steps per episode
    source: np.ndarray  # [M] int64, the task each episode is stored under
    seq: np.ndarray  # [M] int64, episode ids in the store

    def __len__(self) -> int:
        return int(self.length.shape[0])

    def take(self, idx: np.ndarray) -> Episodes:
        """The episodes at positions `idx` (integer indices into the M rows)."""
        idx = np.asarray(idx, dtype=np.int64)
        return Episodes(
            {k: v[idx] for k, v in self.data.items()},
            self.valid[idx],
            self.length[idx],
            self.source[idx],
            self.seq[idx],
        )

    @staticmethod
    def concat(parts: Sequence[Episodes]) -> Episodes:
        """The episodes of `parts` one after the other (same fields and T in every part)."""
        return Episodes(
            {k: np.concatenate([p.data[k] for p in parts]) for k in parts[0].data},
            np.concatenate([p.valid for p in parts]),
            np.concatenate([p.length for p in parts]),
            np.concatenate([p.source for p in parts]),
            np.concatenate([p.seq for p in parts]),
        )


@runtime_checkable
class EpisodeStore(Protocol):
    """The task buffers as relabelers read them: by episode (start and length per stored
    trajectory), never through a copy. Ids are assigned in arrival order over all tasks."""

    n_episodes: int  # episodes ever added (the next one's id)

    def recent_episodes(self, n: int) -> np.ndarray:
        """Ids of the stored episodes among the `n` most recently added, oldest first."""
        ...

    def latest_episodes(self, task_ids: np.ndarray, k: int) -> np.ndarray:
        """Each task's `k` most recent stored episodes: tasks ascending, newest first."""
        ...

    def episodes(
        self, ids: np.ndarray, horizon: int, names: Sequence[str] | None = None
    ) -> Episodes:
        """The episodes `ids`, zero-padded to `horizon` steps."""
        ...
