"""The protocols of the sample transfer: what relabelers, value targets and the transfer
component hand each other, and the view of its critic a base lends them.

`TransferBatch`, `TransferMode` and `Relabeler` (what relabelers select), `TransferWindows`,
`TargetOutput`, `DynamicsModel` and `ValueTarget` (what value targets turn into critic
targets), `CriticView`, `WindowCritic` and `WindowValues` (a base's critic as relabelers and
the transfer component see it) and `TransferRows` (the critic rows a base gets back).
Re-exported by `drat_cli.api`; plugins import them from `drat_cli.plugin`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple, Protocol, runtime_checkable

import numpy as np

from drat_cli.api_families import EpisodeStore, TaskFamily

if TYPE_CHECKING:  # torch takes ~2 s to import: `drat list`, a sweep's driver and its Ray
    import torch  # workers read these protocols and never need it


# -- what relabelers hand over -----------------------------------------------------------
@dataclass
class TransferBatch:
    """Trajectories moved from their source tasks to target tasks, with relabelled rewards.

    Shapes: `[M, T, ...]` for M trajectories of (padded) length T; `valid[M, T]` masks the
    steps that exist. `target_task[M]` and `source_task[M]` are task ids. `reward` is the
    reward under the target task (the family's reward), `dense_reward` its dense version.
    Every field is a numpy array (the dtypes below are the store's; `transfer_batch`
    builds one from `Episodes` read from the store). `tensors()` gives the per-step fields
    as torch tensors. In TRANSFER mode every `target_task` is one of the `train_ids` that
    `select` was given.
    """

    obs: np.ndarray  # [M, T, obs_dim] float32
    action: np.ndarray  # [M, T, action_dim] float32, in [-1, 1]
    pre_tanh_action: np.ndarray  # [M, T, action_dim] float32, the action before its tanh
    next_obs: np.ndarray  # [M, T, obs_dim] float32
    state: np.ndarray  # [M, T, state_dim] float64, what the family's reward reads
    next_state: np.ndarray  # [M, T, state_dim] float64
    reward: np.ndarray  # [M, T] float, the target task's reward (0 on padded steps)
    dense_reward: np.ndarray  # [M, T] float, its dense version (the reward in dense families)
    terminal: np.ndarray  # [M, T] bool, s_{t+1} is terminal
    behaviour_logp: np.ndarray  # [M, T] float32, log μ(a_t | s_t) stored at collection
    valid: np.ndarray  # [M, T] bool, the steps that exist (a prefix of each row)
    source_task: np.ndarray  # [M] int64, the task each trajectory was collected on
    target_task: np.ndarray  # [M] int64, a train task; -1 for a hindsight episode (see `goal`)
    goal: np.ndarray | None = None  # [M, goal_dim] hindsight goals (HTR), else None
    episode: np.ndarray | None = None  # [M] the rows' episode ids in the store, if read there

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def tensors(self, order: np.ndarray | None = None) -> dict[str, torch.Tensor]:
        """The per-step fields consumers train on (`TENSOR_FIELDS`) as float32 / bool tensors
        `[M, T, ...]`, rows in `order` when given."""
        import torch

        out = {}
        for name in TENSOR_FIELDS:
            arr = np.asarray(getattr(self, name))
            if order is not None:
                arr = arr[order]
            t = torch.from_numpy(np.ascontiguousarray(arr))
            out[name] = t.bool() if name in ("terminal", "valid") else t.float()
        return out


# the per-step fields of a TransferBatch that windows and hindsight slots are built from
TENSOR_FIELDS = (
    "obs",
    "action",
    "pre_tanh_action",
    "next_obs",
    "reward",
    "dense_reward",
    "terminal",
    "behaviour_logp",
    "valid",
)


class CriticView(Protocol):
    """What a base lends a relabeler that scores trajectories with its critic (HFR).

    Arrays are numpy; the base runs its networks without gradient.
    """

    discount: float  # γ of the critic's values
    reward_scale: float  # the factor between a family reward and the critic's units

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

    def start_values(
        self, task_ids: np.ndarray, start_obs: np.ndarray, kind: str = "q"
    ) -> np.ndarray:
        """[K, N]: V(s0_n, z_k) for N start observations `[N, obs_dim]` under each of the K
        tasks' latents z_k ~ q(z | that task's own context) (AIR's advantage baseline).
        `kind` q: min(Q1, Q2)(s0, π_det(s0, z), z), Generalized Hindsight's V; v: the base's
        state-value estimate. A base with one kind of value only gives it for both."""
        ...


class TransferMode(str, Enum):
    """How the transfer component uses what a relabeler selects."""

    NONE = "none"  # no transfer: the plain base
    TRANSFER = "transfer"  # D_j for every train task j, mixed into j's critic batch (DRaT)
    HINDSIGHT = "hindsight"  # a pool of episodes, each its own task; the relabeler rewrites
    # meta-batch slots with them when a batch is drawn (HTR)
    MOVE = "move"  # episodes moved in the store to another task, rewards relabelled: the
    # new task's own data from then on, no transferred rows (HFR as its authors run it)


Batch = dict[str, "torch.Tensor"]  # named fields `[n_slots, n, ...]` as a base draws them


@runtime_checkable
class Relabeler(Protocol):
    """Chooses, for each target task, the informative set of trajectories from other tasks.

    `mode` (a TransferMode) says what the transfer component does with `select`'s result:
    - NONE: nothing is selected (plain base);
    - TRANSFER: D_j for every train task j, one TransferBatch whose `target_task` names j;
      windows of it join task j's critic batch with the value target's targets;
    - HINDSIGHT: a pool of relabelled episodes (`target_task = -1`) the relabeler keeps
      until the next `select`; `transform_batch` turns meta-batch slots into them;
    - MOVE: the episodes to move now (`episode` names them, `target_task` their new task,
      `reward` / `dense_reward` their rewards under it); the transfer component moves them
      in the store (`TaskBuffers.move_episodes`: out of their task's replay and encoder
      buffers, into the new task's) and mixes nothing into critic batches. `select` must
      name each episode once: a moved episode is the new task's own data for good.

    Relabelers read trajectories from the one store (the base's replay buffers) by episode
    and never write it (MOVE asks the transfer component to); what they keep themselves is
    small (HFR's decisions), and goes into `state_dict`. What a relabeler needs of a base
    it declares (`mode`, `needs_q_critic`); a base refuses one it cannot serve by these,
    never by its name.
    """

    Config: ClassVar[type[Any]]  # a dataclass of its `relabel:` keys, with `name`
    name: str  # the relabeler's registered name
    mode: TransferMode  # what the transfer component does with `select`'s result (required)
    # optional: whether `select` scores trajectories with the base's Q critic and context
    # encoder (`CriticView.utility`, `start_obs`, `own_context`: HFR); a base that has
    # neither (maml) refuses such a relabeler when the run is built
    needs_q_critic: ClassVar[bool] = False

    def check_family(self, family: TaskFamily) -> None:
        """Raise ValueError when the family cannot be relabelled this way (HTR needs goals);
        called when a run is built, before anything is written."""
        ...

    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None,
    ) -> TransferBatch | None:
        """Once per iteration, after collection: the trajectories to transfer (None: nothing)."""
        ...

    def transform_batch(
        self,
        context: Batch,
        batch: Batch,
        rng: np.random.Generator,
        generator: torch.Generator,
    ) -> None:
        """Relabel a freshly drawn meta-batch in place (context fields obs, action, reward,
        next_obs; RL batch fields as the base names them). A no-op except in HINDSIGHT mode."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """What a resume needs of it: tensors and plain Python values only (no numpy),
        since checkpoints load with `torch.load(weights_only=True)`."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned (after a weights-only round trip)."""
        ...


# -- value targets -----------------------------------------------------------------------
@dataclass
class TransferWindows:
    """`B` windows of `H` consecutive transferred transitions, seen from their target task.

    The transfer component builds these from a TransferBatch with values the base computed
    (its WindowCritic), all under the target task's latent z_j and without gradient; a
    ValueTarget turns them into critic targets. Every field is a torch tensor of shape
    `[B, H]` unless noted.

    Windows lie inside one trajectory. A window shorter than H (its trajectory terminated
    early) is padded after its terminal step: `valid` is False there and the padded values
    are ignored because `done` is True at the last valid step. `w_d` is the dynamics weight
    the target computed for these transitions when the transfer set was built (ones for
    targets that use none).
    """

    reward: torch.Tensor  # target-task reward, reward_scale already applied
    done: torch.Tensor  # bool: s_{t+1} is terminal
    valid: torch.Tensor  # bool: the step exists
    v: torch.Tensor  # V(s_t, z_j)
    q: torch.Tensor  # min(Q1, Q2)(s_t, a_t, z_j)
    v_next: torch.Tensor  # V(s_{t+1}, z_j)
    v_target_next: torch.Tensor  # target network V̄(s_{t+1}, z_j)
    log_pi: torch.Tensor  # log π(a_t | s_t, z_j) of the stored action
    behaviour_logp: torch.Tensor  # log μ(a_t | s_t) stored at collection
    w_d: torch.Tensor  # dynamics weight
    source_task: torch.Tensor  # [B] long
    target_task: torch.Tensor  # [B] long
    # V̄(ŝ'_j, z_j) at p_ψ^j's mean next state; only for targets with `needs_model_next`
    v_target_model_next: torch.Tensor | None = None
    # r̂_j: task j's reward of (s_t, a_t, ŝ'_j), reward_scale applied (the critic's reward
    # field); only for targets with `needs_model_next`. Where a family's reward reads
    # simulator quantities its observation lacks (the locomotion families' x), the model's
    # next state cannot be scored and the relabelled r_j(t) stands in (docs/design.md, dr2)
    reward_model_next: torch.Tensor | None = None


class TargetOutput(NamedTuple):
    """What `ValueTarget.targets` returns for one batch of windows."""

    targets: torch.Tensor  # [B, H] critic targets, 0 on padded steps
    diagnostics: dict[str, float]
    rho_var: torch.Tensor | None  # [B, H] ρ_var (Eq. 10) where the target has a recursion
    rho_var_kept: torch.Tensor | None  # [B, H] bool: entries that count towards ρ_l
    # [B, H] optional per-row loss weights of the transferred rows (`weighting: loss`, the
    # self-normalised weighted DR): the transfer component divides them by their mean over
    # each meta-batch slot's rows and clips to [0, 5]; None: every row weighs 1
    row_weights: torch.Tensor | None = None


class DynamicsModel(Protocol):
    """The part of p_ψ (transfer.dynamics.DynamicsEnsemble) a value target uses for w_d."""

    obs_dim: int
    n_tasks: int  # K, the tasks (members) `predict_all_tasks` returns
    # optional: p_ψ's held-out RMSE of its predicted mean `[K, d]`, per task and dimension,
    # measured by the transfer component after every fit for a target that
    # `needs_heldout_rmse` (`bandwidth: model_rmse`); None: not measured
    heldout_rmse: torch.Tensor | None = None
    # optional: the task classifiers the transfer component fits every iteration for a
    # target that `needs_classifier` (`kernel: classifier`): their `log_ratio(source_task,
    # target_task, obs, act, next_obs)` is log w_d `[...]`; None: not fitted
    classifier: Any = None

    def log_prob(
        self, task_ids: Any, obs: Any, act: Any, next_obs: Any, per_dim: bool = False
    ) -> torch.Tensor: ...

    def min_std(self, task_ids: Any = None, obs: Any = None, act: Any = None) -> float: ...

    def predict_all_tasks(self, obs: Any, act: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std `[K, ..., d]` of the normalised state change under all K tasks."""
        ...

    def normalised_delta(self, obs: Any, next_obs: Any) -> torch.Tensor:
        """The normalised state change of `obs → next_obs` `[..., d]` (the space of
        `predict_all_tasks`)."""
        ...


@runtime_checkable
class ValueTarget(Protocol):
    """Turns transferred windows into critic targets plus diagnostics (pure, no state).

    The transfer component reads `horizon` for every target: a multi-step target sets it
    from its config (`cfg.horizon`) whatever `needs_critic` says, and gets windows of that
    length even when it reads only `v_target_next` (TD(λ) needs no V, Q or π).
    """

    Config: ClassVar[type[Any]]  # a dataclass of its `target:` keys, with `name`
    name: str  # the target's registered name
    horizon: int  # window length H the transfer component samples (1: single steps)
    needs_critic: bool  # whether windows need V, Q and log π (else zeros are passed)
    needs_dynamics: bool  # whether dynamics_weights needs a fitted p_ψ
    updates_rho_l: bool  # whether ρ_l follows the mean ρ_var (DRaE's weights, Alg. 1 l. 13)
    needs_model_next: bool  # whether windows need V̄ at p_ψ^j's predicted next state (drae-mb)
    # diagnostics it reports: the keys of the diagnostics `targets` and `dynamics_weights`
    # return (each logged as target/KEY)
    metrics: tuple[str, ...]
    plots: ClassVar[dict[str, str]]  # diagnostics worth a sweep panel: key -> title
    # optional: how ρ_l follows ρ_var when `updates_rho_l`, "mean" or "clipped_mean"
    rho_l_mode: str = "clipped_mean"
    # optional: whether the transfer component fits the task classifier (`kernel:
    # classifier`) each iteration and hands it to `dynamics_weights` as the dynamics
    # model's `classifier`
    needs_classifier: bool = False
    # optional: whether the transfer component measures p_ψ's held-out RMSE after each fit
    # (`bandwidth: model_rmse`) and hands it to `dynamics_weights` as the dynamics model's
    # `heldout_rmse`
    needs_heldout_rmse: bool = False

    def dynamics_weights(
        self,
        source_task: torch.Tensor,
        target_task: torch.Tensor,
        obs: torch.Tensor,
        act: torch.Tensor,
        next_obs: torch.Tensor,
        dynamics: DynamicsModel | None,
        rho_l: float,
        valid: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """w_d `[M, T]` for the transitions `[M, T, ·]` moved from source to target tasks,
        and diagnostics of the weights; called once per transfer set. `valid[M, T]` marks
        the steps that exist (None: all); padded steps must not enter any diagnostic."""
        ...

    def targets(self, windows: TransferWindows, gamma: float, rho_l: float) -> TargetOutput:
        """Critic targets `[B, H]` of the windows, diagnostics and the ρ_var terms."""
        ...

    def values(self, windows: TransferWindows, gamma: float) -> torch.Tensor | None:
        """The estimates V̂(s_t) `[B, H]` themselves (None: the target has no estimator)."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Its state for a checkpoint: tensors and plain Python values only (no numpy)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned (after a weights-only round trip)."""
        ...


# -- the transfer component and a base's critic ------------------------------------------
@dataclass
class WindowValues:
    """A base's critic on `[B, H]` windows under given latents (no gradient)."""

    v: torch.Tensor  # V(s_t, z)
    q: torch.Tensor  # min(Q1, Q2)(s_t, a_t, z)
    v_next: torch.Tensor  # V(s_{t+1}, z)
    v_target_next: torch.Tensor  # V̄(s_{t+1}, z)
    log_pi: torch.Tensor  # log π(a_t | s_t, z)


class WindowCritic(CriticView, Protocol):
    """The narrow view a base lends the transfer component (and, as a CriticView, the
    relabelers): its critic on given windows under given latents, nothing else of the base.

    Two members serve bases other than PEARL (the `maml` base, docs/design.md): `window`,
    the windows' other stored fields, for critics whose values need more than states and
    actions (MAML's linear baseline reads each step's index `step` in its trajectory, its
    Q̂ = r + γ V̂(s') the `reward` and `terminal` fields), and `behaviour_is_policy`, True
    when every stored action the transfer component can select was drawn from the very
    policy the critic's log π is (an on-policy base's pre-update data): the transfer
    component then takes the stored behaviour log-probability as log π, so ρπ = 1 exactly,
    not up to rounding."""

    reward_field: str  # "reward" or "dense_reward": which stored reward the critic learns
    behaviour_is_policy: bool  # True: log π = the stored log μ, ρπ = 1 (PEARL: False)

    def window_values(
        self,
        obs: torch.Tensor,  # [B, H, obs_dim]
        action: torch.Tensor,  # [B, H, action_dim]
        pre_tanh_action: torch.Tensor,  # [B, H, action_dim]
        next_obs: torch.Tensor,  # [B, H, obs_dim]
        z: torch.Tensor,  # [B, latent] one latent per window
        needs_critic: bool,  # False: only v_target_next is needed, the rest may be zeros
        # the windows' fields `[B, H, ...]` by name (obs, reward, terminal, valid, step: t of
        # each step in its trajectory, ...); None where a caller has none to give
        window: Mapping[str, torch.Tensor] | None = None,
    ) -> WindowValues:
        """The critic on `B` windows of `H` steps, window b under latent `z[b]` (`z[B,
        latent]`), without gradient: `WindowValues` of `[B, H]` tensors on the windows'
        device. `obs` / `next_obs` are `[B, H, obs_dim]`, `action` / `pre_tanh_action`
        `[B, H, action_dim]` (log π is of the stored pre-tanh action). With
        `needs_critic=False` only `v_target_next` is read (the rest may be zeros).
        `window` holds the windows' other fields `[B, H, ...]` by name (obs, reward,
        terminal, valid, step: each step's index in its trajectory, ...), or None."""
        ...

    def infer_z(self, task_ids: np.ndarray) -> torch.Tensor:
        """[K, latent] z ~ q(z | context) from each task's encoder buffer."""
        ...


@dataclass
class TransferRows:
    """Extra critic rows: transitions of meta-batch slot `slot[k]` with fixed critic `target[k]`.

    The optional fields are what a policy-gradient base (`maml`) needs to turn a row into a
    likelihood-ratio term with advantage `target − value`: the stored (unsquashed) action
    its log-density is of, the behaviour log-probability and the critic's V(s_t) under the
    slot's latent; PEARL reads none of them."""

    obs: torch.Tensor  # [K, obs_dim]
    action: torch.Tensor  # [K, action_dim]
    slot: torch.Tensor  # [K] long, index into the meta-batch
    target: torch.Tensor  # [K]
    pre_tanh_action: torch.Tensor | None = None  # [K, action_dim]
    behaviour_logp: torch.Tensor | None = None  # [K] log μ(a_t | s_t)
    value: torch.Tensor | None = None  # [K] V(s_t, z_slot) as the WindowCritic gave it
    # [K] the rows' loss weights (`target.weighting: loss`: w_d / mean_slot(w_d), clipped to
    # [0, 5]); None: every transferred row weighs as an own row does
    weight: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.slot.shape[0])
