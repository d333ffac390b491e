"""The small protocols every component meets through.

No component imports another component's concrete class: a base sees a `TaskFamily`, a
`VecEnv` made by a `Backend`, a `Relabeler` and a `ValueTarget`, nothing more. Every plugin
class carries a `Config` dataclass holding its defaults; the config layer builds the
plugin's section of the run config from it.

Array conventions: environments and reward functions speak numpy (float64 states and
observations, float32 is accepted); learners speak torch. Actions are always normalised to
[-1, 1] per dimension; a family scales them to its actuators.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

PLUGIN_GROUPS: tuple[str, ...] = (
    "drat.envs",
    "drat.backends",
    "drat.bases",
    "drat.relabelers",
    "drat.targets",
)


@dataclass(frozen=True)
class TaskSet:
    """All tasks of a family as arrays, so rewards and dynamics vectorise over tasks.

    `goals[k]` is task k's goal (shape `[n, goal_dim]`, goal_dim 0 when the family has none);
    `params[name][k]` is task k's multiplier array for a physics field such as `body_mass`
    (empty dict when dynamics do not vary). Task ids index these arrays.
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

    Config: ClassVar[type]
    name: str
    obs_dim: int
    state_dim: int
    action_dim: int
    max_path_length: int
    sparse: bool
    shared_reward: bool  # True when tasks differ only in dynamics
    backends: tuple[str, ...]  # supported backend names; the first is the default
    tasks: TaskSet
    train_ids: np.ndarray
    test_ids: np.ndarray

    def reward(
        self,
        task_ids: np.ndarray,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        dense: bool = False,
    ) -> np.ndarray:
        """Reward of task(s) `task_ids` (broadcast against `state.shape[:-1]`) for transitions."""
        ...

    def terminated(self, next_state: np.ndarray) -> np.ndarray:
        """Termination flags for states `[..., state_dim]` (all False where tasks never end)."""
        ...

    def describe(self) -> dict[str, Any]:
        """Human-readable facts for `drat envs show`: sizes, horizon, varying parameters, reward."""
        ...

    # Goal families (goal_dim > 0) also provide, for hindsight relabelling (HTR):
    #   reward_for_goals(goals[..., G], state, action, next_state, dense=False) -> reward
    #   goal_from_state(state[..., state_dim]) -> goals[..., G]   (the goal a state achieves)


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

    def step(self, actions: np.ndarray) -> StepOut:
        """Step every slot with `actions[n, action_dim]` in [-1, 1]."""
        ...


@runtime_checkable
class Backend(Protocol):
    """A simulator that builds batched environments for a family."""

    Config: ClassVar[type]
    name: str

    def make(self, family: TaskFamily, n_slots: int) -> VecEnv: ...


@dataclass
class TransferBatch:
    """Trajectories moved from their source tasks to target tasks, with relabelled rewards.

    Shapes: `[M, T, ...]` for M trajectories of (padded) length T; `valid[M, T]` masks the
    steps that exist. `target_task[M]` and `source_task[M]` are task ids. `reward` is the
    reward under the target task (the family's reward), `dense_reward` its dense version.
    """

    obs: np.ndarray
    action: np.ndarray
    pre_tanh_action: np.ndarray
    next_obs: np.ndarray
    state: np.ndarray
    next_state: np.ndarray
    reward: np.ndarray
    dense_reward: np.ndarray
    terminal: np.ndarray
    behaviour_logp: np.ndarray
    valid: np.ndarray
    source_task: np.ndarray
    target_task: np.ndarray  # -1 for a hindsight episode (its own task, see `goal`)
    goal: np.ndarray | None = None  # [M, goal_dim] hindsight goals (HTR), else None

    def __len__(self) -> int:
        return int(self.obs.shape[0])


class CriticView(Protocol):
    """What a base lends a relabeler that scores trajectories with its critic (HFR, AIR-adv).

    Arrays are numpy; the base runs its networks without gradient.
    """

    def utility(
        self,
        obs: np.ndarray,  # [K, L, obs_dim] context transitions of K candidates
        action: np.ndarray,  # [K, L, action_dim]
        reward: np.ndarray,  # [K, L] rewards under the candidate task
        next_obs: np.ndarray,  # [K, L, obs_dim]
        mask: np.ndarray,  # [K, L] bool, valid context entries
        start_obs: np.ndarray,  # [K, S, obs_dim]
    ) -> np.ndarray:
        """[K]: mean over S start states of min Q(s0, a ~ π(·|s0, z), z), z ~ q(z | context)."""
        ...

    def start_obs(self, task_ids: np.ndarray, n: int) -> np.ndarray:
        """[K, n, obs_dim] start observations drawn from each task's replay buffer."""
        ...

    def own_context(self, task_ids: np.ndarray, n: int) -> dict[str, np.ndarray]:
        """n transitions per task from its encoder buffer: obs, action, reward, next_obs."""
        ...


@runtime_checkable
class Relabeler(Protocol):
    """Chooses, for each target task, the informative set of trajectories from other tasks.

    `mode` says how a base uses what `select` returns:
    - "none": no transfer (plain PEARL);
    - "transfer": D_j for every train task j, one TransferBatch whose `target_task` names j;
      the base mixes windows of it into task j's critic batch with the value target's values;
    - "hindsight" (HTR): a pool of relabelled episodes with `target_task = -1`, each one a
      task of its own; the base turns a meta-batch slot into such an episode with
      probability `cfg.relabel_prob` (context and RL batch both from the episode).

    The relabeler keeps its own cache of recent trajectories from `observe`, which is part
    of its `state_dict` so that a resumed run selects exactly as an uninterrupted one.
    """

    Config: ClassVar[type]
    name: str
    mode: str

    def observe(self, task: int, path: dict[str, np.ndarray]) -> None:
        """Every trajectory collected on a train task, as arrays `[L, ...]` (buffer fields)."""
        ...

    def select(
        self,
        family: TaskFamily,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None,
    ) -> TransferBatch | None:
        """Once per iteration, after collection: the trajectories to transfer (None: nothing)."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    # optional: check_family(family) raises ValueError when the family cannot be relabelled
    # this way (HTR needs goals); called when a run is built, before anything is written.


@runtime_checkable
class ValueTarget(Protocol):
    """Turns transferred windows into critic targets plus diagnostics."""

    Config: ClassVar[type]
    name: str


@runtime_checkable
class Base(Protocol):
    """A meta-RL learner: owns its networks, buffers and RNG-driven collection."""

    Config: ClassVar[type]
    name: str

    def initial_collection(self) -> dict[str, float]: ...

    def train_iteration(self, iteration: int) -> dict[str, float]: ...

    def evaluate(self, split: str, episodes: int, rng: np.random.Generator) -> dict[str, Any]: ...

    def env_steps(self) -> int: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


@dataclass
class TransferWindows:
    """`B` windows of `H` consecutive transferred transitions, seen from their target task.

    A base builds these from a TransferBatch with its own networks, all evaluated with the
    target task's latent z_j and without gradient; a ValueTarget turns them into critic
    targets. Every field is a torch tensor of shape `[B, H]` unless noted.

    Windows lie inside one trajectory. A window shorter than H (its trajectory terminated
    early) is padded after its terminal step: `valid` is False there and the padded values
    are ignored because `done` is True at the last valid step. `w_d` is the dynamics weight
    the target computed for these transitions when the transfer set was built (ones for
    targets that use none).
    """

    reward: Any  # target-task reward, reward_scale already applied
    done: Any  # bool: s_{t+1} is terminal
    valid: Any  # bool: the step exists
    v: Any  # V(s_t, z_j)
    q: Any  # min(Q1, Q2)(s_t, a_t, z_j)
    v_next: Any  # V(s_{t+1}, z_j)
    v_target_next: Any  # target network V̄(s_{t+1}, z_j)
    log_pi: Any  # log π(a_t | s_t, z_j) of the stored action
    behaviour_logp: Any  # log μ(a_t | s_t) stored at collection
    w_d: Any  # dynamics weight
    source_task: Any  # [B] long
    target_task: Any  # [B] long
