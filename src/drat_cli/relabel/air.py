"""`air`: approximate inverse-RL relabelling (Generalized Hindsight).

Candidates are the `candidates_per_task` most recent trajectories of every train task (N
candidates for one per task, as the DRaT paper does). Each is relabelled to the task under
which it beats the largest share of the recent cache (its percentile rank there), not the
task under which its raw return is largest: returns of different tasks live on different
scales, ranks do not. Ties go to the higher raw return; a tie that remains goes to the
trajectory's own task when that is among the tied (so it is not transferred: early in a
sparse family every return is 0 and nothing is learned by moving it), else to the lowest
task id.

Generalized Hindsight stores the relabelled copy and keeps the original. The original copy
is already in its own task's buffer, so D_j only holds candidates of other tasks that were
relabelled to j; a candidate whose best task is its own is not transferred.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import (
    CriticView,
    Episodes,
    EpisodeStore,
    TaskFamily,
    TransferBatch,
    TransferMode,
)
from drat_cli.relabel.episodes import (
    TRAJ_FIELDS,
    StoreRelabeler,
    dense_rewards,
    reward_matrix,
    transfer_batch,
)


@dataclass
class AIRRelabelConfig:
    name: str = "air"
    cache_size: int = 500  # recent trajectories (all train tasks) the candidates are ranked in
    candidates_per_task: int = 1  # most recent trajectories of each train task relabelled

    RANGES: ClassVar[dict[str, str]] = {"cache_size": ">= 1", "candidates_per_task": ">= 1"}


def percentile_scores(candidate_returns: np.ndarray, cache_returns: np.ndarray) -> np.ndarray:
    """`[N, K]` twice the mid-percentile rank count of each candidate in the cache per task:
    2·#(cache < R) + #(cache == R), exact integers so that ties compare exactly."""
    c, r = candidate_returns[:, None, :], cache_returns[None, :, :]
    return 2 * np.sum(r < c, axis=1) + np.sum(r == c, axis=1)


def air_choice(
    candidate_returns: np.ndarray,
    cache_returns: np.ndarray,
    own_column: np.ndarray | None = None,
) -> np.ndarray:
    """For each candidate (row of `candidate_returns[N, K]`), the column of the task where
    its percentile rank in `cache_returns[M, K]` is highest; ties: higher return, then the
    candidate's own column (`own_column[N]`, -1 for none) if tied, then the lowest column."""
    score = percentile_scores(candidate_returns, cache_returns)
    best = score == score.max(axis=1, keepdims=True)
    tied = np.where(best, candidate_returns, -np.inf)
    best &= tied == tied.max(axis=1, keepdims=True)
    choice = np.argmax(best, axis=1)
    if own_column is not None:
        rows = np.arange(len(choice))
        own_ok = (own_column >= 0) & best[rows, np.clip(own_column, 0, None)]
        choice = np.where(own_ok, own_column, choice)
    return choice


class AIRRelabel(StoreRelabeler):
    """D_j = recent trajectories of other tasks that rank highest (percentile) under task j."""

    Config = AIRRelabelConfig
    name = "air"
    mode = TransferMode.TRANSFER

    def __init__(self, cfg: Any = None) -> None:
        super().__init__(cfg)
        if int(self.cfg.candidates_per_task) < 1:
            raise ValueError(
                f"relabel.candidates_per_task must be at least 1 "
                f"(got {self.cfg.candidates_per_task})."
            )

    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None = None,
    ) -> TransferBatch | None:
        """One reward call for the return matrix over candidates ∪ window; no randomness."""
        window = self.recent(store, family)
        if len(window) == 0:
            return None
        targets = np.sort(np.asarray(train_ids, dtype=np.int64))
        ids = store.latest_episodes(targets, int(self.cfg.candidates_per_task))
        candidates = store.episodes(ids, int(family.max_path_length), TRAJ_FIELDS)
        n = len(candidates)
        if n == 0:
            return None
        both = Episodes.concat([candidates, window])
        per_step = reward_matrix(family, targets, both)  # [K, N + M, T]
        returns = per_step.sum(-1).T  # [N + M, K]
        own = np.searchsorted(targets, candidates.source)
        own = np.where(
            (own < len(targets))
            & (targets[np.clip(own, 0, len(targets) - 1)] == candidates.source),
            own,
            -1,
        )
        choice = air_choice(returns[:n], returns[n:], own)
        moved = np.flatnonzero(targets[choice] != candidates.source)
        if len(moved) == 0:
            return None
        chosen = candidates.take(moved)
        target = targets[choice[moved]]
        reward = per_step[choice[moved], moved]
        dense = dense_rewards(family, target, chosen, reward)
        return transfer_batch(chosen, target, reward, dense)
