"""`air`: approximate inverse-RL relabelling (Generalized Hindsight).

Candidates are the `candidates_per_task` most recent trajectories of every train task (N
candidates for one per task, as the DRaT paper does). Each is relabelled to the task under
which it beats the largest share of the recent cache (its percentile rank there), not the
task under which its raw return is largest: returns of different tasks live on different
scales, ranks do not. Ties (the norm in sparse families, where most returns are 0) go, by
default (`tie_break: advantage`), to the task of the highest advantage, Generalized
Hindsight's rule: the trajectory's discounted, reward-scaled return under the task minus
the critic's V(s_0, z_k) at its start state under that task's latent. `tie_break: return`
(this project's rule before issue 11) breaks them by raw return instead, and a tie that
remains goes to the trajectory's own task when that is among the tied (so it is not
transferred), else to the lowest task id.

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
    as_numpy,
    dense_rewards,
    reward_matrix,
    transfer_batch,
)


@dataclass
class AIRRelabelConfig:
    name: str = "air"
    cache_size: int = 500  # recent trajectories (all train tasks) the candidates are ranked in
    candidates_per_task: int = 1  # most recent trajectories of each train task relabelled
    # how percentile ties are broken: advantage (Generalized Hindsight: return − V(s_0, z_k),
    # needs the critic) | return (the higher raw return)
    tie_break: str = "advantage"

    RANGES: ClassVar[dict[str, str]] = {
        "cache_size": ">= 1",
        "candidates_per_task": ">= 1",
        "tie_break": "{return, advantage}",
    }


TIE_BREAKS = ("return", "advantage")


def percentile_scores(candidate_returns: np.ndarray, cache_returns: np.ndarray) -> np.ndarray:
    """`[N, K]` twice the mid-percentile rank count of each candidate in the cache per task:
    2·#(cache < R) + #(cache == R), exact integers so that ties compare exactly."""
    c, r = candidate_returns[:, None, :], cache_returns[None, :, :]
    return 2 * np.sum(r < c, axis=1) + np.sum(r == c, axis=1)


def air_choice(
    candidate_returns: np.ndarray,
    cache_returns: np.ndarray,
    own_column: np.ndarray | None = None,
    tie_key: np.ndarray | None = None,
) -> np.ndarray:
    """For each candidate (row of `candidate_returns[N, K]`), the column of the task where
    its percentile rank in `cache_returns[M, K]` is highest; ties: the higher `tie_key[N, K]`
    (default: the return itself; AIR's advantage rule passes return − V(s_0, z_k)), then
    the candidate's own column (`own_column[N]`, -1 for none) if tied, then the lowest."""
    score = percentile_scores(candidate_returns, cache_returns)
    best = score == score.max(axis=1, keepdims=True)
    key = candidate_returns if tie_key is None else tie_key
    tied = np.where(best, key, -np.inf)
    best &= tied == tied.max(axis=1, keepdims=True)
    choice = np.argmax(best, axis=1)
    if own_column is not None:
        rows = np.arange(len(choice))
        own_ok = (own_column >= 0) & best[rows, np.clip(own_column, 0, None)]
        choice = np.where(own_ok, own_column, choice)
    return choice


def advantages(
    per_step: np.ndarray, start_obs: np.ndarray, task_ids: np.ndarray, critic: CriticView
) -> np.ndarray:
    """`[N, K]` Generalized Hindsight's advantage of each candidate under each task:
    reward_scale · Σ_t γ^t r_k(t) − V(s_0, z_k), in the critic's units (`per_step[K, N, T]`
    the candidates' rewards under the tasks, `start_obs[N, d]` their first observations)."""
    disc = float(critic.discount) ** np.arange(per_step.shape[-1])
    ret = float(critic.reward_scale) * (per_step * disc).sum(-1)  # [K, N]
    values = critic.start_values(task_ids, as_numpy(start_obs))  # [K, N]
    return (ret - values).T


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
        if str(self.cfg.tie_break) not in TIE_BREAKS:
            raise ValueError(
                f"relabel.tie_break must be one of {', '.join(TIE_BREAKS)} "
                f"(got {self.cfg.tie_break!r})."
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
        key = None
        if str(self.cfg.tie_break) == "advantage" and critic is not None:
            key = advantages(per_step[:, :n], candidates.data["obs"][:, 0], targets, critic)
        choice = air_choice(returns[:n], returns[n:], own, key)
        moved = np.flatnonzero(targets[choice] != candidates.source)
        if len(moved) == 0:
            return None
        chosen = candidates.take(moved)
        target = targets[choice[moved]]
        reward = per_step[choice[moved], moved]
        dense = dense_rewards(family, target, chosen, reward)
        return transfer_batch(chosen, target, reward, dense)
