"""What every relabeler shares: reading trajectories from the one store, and the vectorised
relabelling helpers.

Relabelers read whole trajectories from the base's replay buffers through their episode
index (buffers.TaskBuffers): the `cache_size` most recent stored trajectories over all
train tasks (the window every relabeler selects from), and each task's most recent ones.
Nothing is copied between iterations; a selection is gathered when `select` runs, padded
to the family's `max_path_length`. Rewards under other tasks are recomputed with one
broadcast call of the family's reward over all (trajectory, step) pairs, never per step.

Return convention: the undiscounted sum of the family's reward over a trajectory's valid
steps: the DRaT paper ranks by "the total reward" (Sec. 5.1), and it keeps the relabeler
free of a discount it would otherwise have to share with the base. (Generalized
Hindsight's code ranks by discounted return; with γ = 0.99 and horizons of 20–200 the two
order trajectories almost alike.)
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch

from drat_cli.api import (
    Batch,
    CriticView,
    Episodes,
    EpisodeStore,
    TaskFamily,
    TransferBatch,
    TransferMode,
)
from drat_cli.ranges import check_config

# The buffer fields a trajectory needs to be transferred.
TRAJ_FIELDS: tuple[str, ...] = (
    "obs",
    "action",
    "pre_tanh_action",
    "next_obs",
    "state",
    "next_state",
    "reward",
    "dense_reward",
    "terminal",
    "behaviour_logp",
)


def as_numpy(value: Any) -> np.ndarray:
    """Numpy view of an array or a (CPU) torch tensor."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


# -- vectorised relabelling ---------------------------------------------------------------
def step_rewards(
    family: TaskFamily, task_ids: np.ndarray, rows: Episodes, dense: bool = False
) -> np.ndarray:
    """`[M, T]` rewards of each row's steps under `task_ids[M]`, 0 on padded steps.

    One call of `family.reward` (task ids `[M, 1]` against states `[M, T, dim]`).
    """
    ids = np.asarray(task_ids, dtype=np.int64)[:, None]
    d = rows.data
    r = family.reward(ids, d["state"], d["action"], d["next_state"], dense=dense)
    r = np.broadcast_to(np.asarray(r, dtype=np.float64), rows.valid.shape)
    return np.where(rows.valid, r, 0.0)


def reward_matrix(family: TaskFamily, task_ids: np.ndarray, rows: Episodes) -> np.ndarray:
    """`[K, M, T]` family rewards of every row under every task, 0 on padded steps.

    One call of `family.reward` (task ids `[K, 1, 1]` against states `[1, M, T, dim]`).
    """
    ids = np.asarray(task_ids, dtype=np.int64)[:, None, None]
    d = rows.data
    r = family.reward(ids, d["state"][None], d["action"][None], d["next_state"][None])
    r = np.broadcast_to(np.asarray(r, dtype=np.float64), (len(ids), *rows.valid.shape))
    return np.where(rows.valid[None], r, 0.0)


def dense_rewards(
    family: TaskFamily, task_ids: np.ndarray, rows: Episodes, reward: np.ndarray
) -> np.ndarray:
    """The dense version of `reward` (already the family reward under `task_ids`).

    Dense families' dense reward is their reward (api.StepOut), so only sparse families
    pay the second call.
    """
    if not family.sparse:
        return reward
    return step_rewards(family, task_ids, rows, dense=True)


def transfer_batch(
    rows: Episodes,
    target_task: np.ndarray,
    reward: np.ndarray,
    dense_reward: np.ndarray,
    goal: np.ndarray | None = None,
) -> TransferBatch:
    """A TransferBatch of `rows` moved to `target_task[M]` with the given relabelled rewards."""
    d = rows.data
    return TransferBatch(
        obs=d["obs"],
        action=d["action"],
        pre_tanh_action=d["pre_tanh_action"],
        next_obs=d["next_obs"],
        state=d["state"],
        next_state=d["next_state"],
        reward=np.where(rows.valid, reward, 0.0).astype(np.float32),
        dense_reward=np.where(rows.valid, dense_reward, 0.0).astype(np.float32),
        terminal=d["terminal"] & rows.valid,
        behaviour_logp=d["behaviour_logp"],
        valid=rows.valid,
        source_task=rows.source.astype(np.int64),
        target_task=np.asarray(target_task, dtype=np.int64),
        goal=goal,
        episode=rows.seq.copy(),
    )


def config_of(cfg: Any, config_cls: type) -> Any:
    """The plugin config: the dataclass's defaults when `cfg` is None, else `cfg` as given
    (a dataclass or an omegaconf DictConfig with the same keys)."""
    return config_cls() if cfg is None else cfg


class RelabelerDefaults:
    """The optional members of the Relabeler protocol, as no-ops: nothing to check about the
    family, no batch transform, no state, no need of a Q critic."""

    needs_q_critic: ClassVar[bool] = False  # select reads no Q critic (HFR's says True)

    def check_family(self, family: TaskFamily) -> None:
        del family

    def transform_batch(
        self, context: Batch, batch: Batch, rng: np.random.Generator, generator: torch.Generator
    ) -> None:
        del context, batch, rng, generator

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state


class StoreRelabeler(RelabelerDefaults):
    """What every built-in relabeler shares: its window onto the store, no batch transform,
    nothing to check, no state. Subclasses set `Config`, `name`, `mode` and `select`."""

    Config: ClassVar[type]
    name: str
    mode: TransferMode  # set on the class; HFR's depends on its config (relabel.move)

    def __init__(self, cfg: Any = None) -> None:
        self.cfg = config_of(cfg, self.Config)
        check_config(self.cfg, self.Config, "relabel")  # its RANGES, as a composed config's
        self.window = int(self.cfg.cache_size)

    def recent(self, store: EpisodeStore, family: TaskFamily) -> Episodes:
        """The window: the `cache_size` most recent stored trajectories, oldest first."""
        return store.episodes(
            store.recent_episodes(self.window), int(family.max_path_length), TRAJ_FIELDS
        )

    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None,
    ) -> TransferBatch | None:
        raise NotImplementedError
