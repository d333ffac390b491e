"""`return`: the highest-return trajectories of other tasks (DRaT Alg. 1 line 8).

Meant for families whose tasks share one reward (`family.shared_reward`, e.g. the
`*-params` families that differ only in dynamics), where "informative for task j" simply
means "high reward". It relabels anyway (rewards recomputed under j with the family's reward),
so it runs on any family; there it ranks by return under the target task.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from drat_cli.api import (
    CriticView,
    EpisodeStore,
    Relabeler,
    TaskFamily,
    TransferBatch,
    TransferMode,
)
from drat_cli.relabel.episodes import (
    StoreRelabeler,
    dense_rewards,
    reward_matrix,
    transfer_batch,
)


@dataclass
class ReturnRelabelConfig:
    name: str = "return"
    cache_size: int = 500  # recent trajectories (all train tasks) the top-k is taken from
    top_k: int = 5  # trajectories per target task

    RANGES: ClassVar[dict[str, str]] = {"cache_size": ">= 1", "top_k": ">= 1"}


def top_k_by_return(
    returns: np.ndarray, source: np.ndarray, targets: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """For each target task (row of `returns[K, M]`), the columns of the `k` highest returns
    among trajectories from other tasks; ties go to the later column (columns must be
    ordered oldest first, so the later one is the more recent).

    Returns `(target_index, column)` pairs as two flat arrays.
    """
    masked = np.where(source[None, :] == targets[:, None], -np.inf, returns)
    reversed_cols = masked[:, ::-1]
    order = np.argsort(-reversed_cols, axis=1, kind="stable")[:, :k]
    cols = masked.shape[1] - 1 - order
    rows = np.repeat(np.arange(len(targets))[:, None], cols.shape[1], axis=1)
    keep = np.isfinite(masked[rows, cols])
    return rows[keep], cols[keep]


class ReturnRelabel(StoreRelabeler):
    """D_j = the `top_k` recent trajectories of other tasks with the highest return under j."""

    Config = ReturnRelabelConfig
    name = "return"
    mode = TransferMode.TRANSFER

    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None = None,
    ) -> TransferBatch | None:
        """Rank the window under every train task with one reward call; no randomness."""
        rows = self.recent(store, family)
        if len(rows) == 0:
            return None
        targets = np.sort(np.asarray(train_ids, dtype=np.int64))
        per_step = reward_matrix(family, targets, rows)  # [K, M, T]
        ti, col = top_k_by_return(per_step.sum(-1), rows.source, targets, int(self.cfg.top_k))
        if len(col) == 0:
            return None
        chosen = rows.take(col)
        reward = per_step[ti, col]
        dense = dense_rewards(family, targets[ti], chosen, reward)
        return transfer_batch(chosen, targets[ti], reward, dense)


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Relabeler] = ReturnRelabel
