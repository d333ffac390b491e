"""`air`: approximate inverse-RL relabelling (Generalized Hindsight).

Candidates (`candidates: all`, Generalized Hindsight's setting) are every trajectory of a
train task stored since the previous selection: each new trajectory is relabelled once.
`candidates: per_task` takes the `candidates_per_task` most recent trajectories of every
train task instead (N candidates for one per task, as the DRaT paper does). Each is
relabelled to the task under
which it beats the largest share of the recent cache (its percentile rank there), not the
task under which its raw return is largest: returns of different tasks live on different
scales, ranks do not. Ties (the norm in sparse families, where most returns are 0) go, by
default (`tie_break: advantage`), to the task of the highest advantage, Generalized
Hindsight's rule: the trajectory's discounted, reward-scaled return under the task minus
the critic's V(s_0, z_k) at its start state under that task's latent. `tie_break: return`
(this project's earlier rule; docs/results.md, "A dynamics weight that carries
information, and a fair comparison") breaks them by raw return instead, and a tie that
remains goes to the trajectory's own task when that is among the tied (so it is not
transferred), else to the lowest task id.

Generalized Hindsight stores the relabelled copy and keeps the original. The original copy
is already in its own task's buffer, so D_j only holds candidates of other tasks that were
relabelled to j; a candidate whose best task is its own is not transferred. With
`min_return` set (sparse families), neither is a candidate whose return under its chosen
task is at most `min_return`.

The relabelled copies are kept, as Generalized Hindsight keeps them in its replay buffer:
each target's pool is a FIFO of the `pool_size` trajectories most recently relabelled to
it, and D_j is the whole pool, not only this iteration's choices (`pool_size: 0`: D_j is
rebuilt from this iteration's choices alone, the DRaT paper's reading). The pool holds
episode ids, not copies: a pooled trajectory is read from the store, its rewards recomputed
under its target, when D_j is built, and it leaves the pool when the store overwrites it
(its original left the replay buffer, as Generalized Hindsight's copy would leave its own).
The pool and the id of the next new trajectory are the relabeler's state (checkpointed).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from drat_cli.api import (
    CriticView,
    Episodes,
    EpisodeStore,
    Relabeler,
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
    step_rewards,
    transfer_batch,
)


@dataclass
class AIRRelabelConfig:
    name: str = "air"
    cache_size: int = 500  # recent trajectories (all train tasks) the candidates are ranked in
    # all: every train-task trajectory stored since the last selection (Generalized
    # Hindsight) | per_task: each train task's `candidates_per_task` most recent (the paper)
    candidates: str = "all"
    candidates_per_task: int = 1  # per_task: most recent trajectories of each task relabelled
    # trajectories kept per target task (a FIFO of relabelled copies, D_j = the pool); 40 is
    # Generalized Hindsight's default buffer (100,000 transitions of T = 15, half of them
    # relabelled copies: the copies of its last ≈3,300 trajectories) over 80 train tasks,
    # docs/design.md; 0: D_j holds this iteration's choices only (the DRaT paper)
    pool_size: int = 40
    # a candidate whose return under its chosen task is at most this is not transferred
    # (sparse families: 0); None: off
    min_return: float | None = None
    # how percentile ties are broken: advantage (Generalized Hindsight: return − V(s_0, z_k),
    # needs the critic) | return (the higher raw return)
    tie_break: str = "advantage"
    # V(s_0, z_k) of the advantage: q (Generalized Hindsight: min(Q1, Q2)(s_0, π_det(s_0, z),
    # z)) | v (the base's state-value network, where it has one: PEARL's V(s, z))
    start_value: str = "q"

    RANGES: ClassVar[dict[str, str]] = {
        "cache_size": ">= 1",
        "candidates": "{all, per_task}",
        "candidates_per_task": ">= 1",
        "pool_size": ">= 0",
        "tie_break": "{return, advantage}",
        "start_value": "{q, v}",
    }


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
    per_step: np.ndarray,
    start_obs: np.ndarray,
    task_ids: np.ndarray,
    critic: CriticView,
    start_value: str = "q",
) -> np.ndarray:
    """`[N, K]` Generalized Hindsight's advantage of each candidate under each task:
    reward_scale · Σ_t γ^t r_k(t) − V(s_0, z_k), in the critic's units (`per_step[K, N, T]`
    the candidates' rewards under the tasks, `start_obs[N, d]` their first observations;
    `start_value` which V the critic gives, CriticView.start_values)."""
    disc = float(critic.discount) ** np.arange(per_step.shape[-1])
    ret = float(critic.reward_scale) * (per_step * disc).sum(-1)  # [K, N]
    values = critic.start_values(task_ids, as_numpy(start_obs), start_value)  # [K, N]
    return (ret - values).T


def fifo_keep(target: np.ndarray, size: int) -> np.ndarray:
    """Mask over pool entries (`target[P]`, oldest first): each target's `size` newest."""
    rev = np.asarray(target, dtype=np.int64)[::-1]
    order = np.argsort(rev, kind="stable")
    grouped = rev[order]
    rank = np.empty(len(rev), dtype=np.int64)
    rank[order] = np.arange(len(rev)) - np.searchsorted(grouped, grouped, side="left")
    return (rank < int(size))[::-1]


class AIRRelabel(StoreRelabeler):
    """D_j = trajectories of other tasks that ranked highest (percentile) under task j, kept
    in j's FIFO pool of relabelled copies."""

    Config = AIRRelabelConfig
    name = "air"
    mode = TransferMode.TRANSFER

    def __init__(self, cfg: Any = None) -> None:
        super().__init__(cfg)
        self.pool_size = int(self.cfg.pool_size)
        self.min_return = None if self.cfg.min_return is None else float(self.cfg.min_return)
        self.seen = 0  # id of the first trajectory not yet a candidate (candidates: all)
        self.pool_episode = np.zeros(0, dtype=np.int64)  # pooled episode ids, oldest first
        self.pool_target = np.zeros(0, dtype=np.int64)  # and the task each was relabelled to

    # -- state (tensors and plain values: checkpoints load with weights_only=True) ---------
    def state_dict(self) -> dict[str, Any]:
        return {
            "seen": int(self.seen),
            "pool_episode": torch.from_numpy(self.pool_episode.copy()),
            "pool_target": torch.from_numpy(self.pool_target.copy()),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """An older checkpoint's empty state: no pool, every stored trajectory a candidate."""
        self.seen = int(state.get("seen", 0))
        empty = torch.zeros(0, dtype=torch.int64)
        self.pool_episode = as_numpy(state.get("pool_episode", empty)).astype(np.int64)
        self.pool_target = as_numpy(state.get("pool_target", empty)).astype(np.int64)

    def candidate_ids(self, store: EpisodeStore, targets: np.ndarray) -> np.ndarray:
        """This selection's candidates: per_task, each task's most recent; all, every
        trajectory stored since the last selection (oldest first)."""
        if str(self.cfg.candidates) == "per_task":
            return store.latest_episodes(targets, int(self.cfg.candidates_per_task))
        return store.recent_episodes(int(store.n_episodes) - int(self.seen))

    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None = None,
    ) -> TransferBatch | None:
        """One reward call for the return matrix over candidates ∪ window (one more for the
        pool's rewards under their targets); no randomness."""
        targets = np.sort(np.asarray(train_ids, dtype=np.int64))
        if int(store.n_episodes) < self.seen:  # a store that started afresh: nothing pooled
            self.seen = 0
            self.pool_episode = self.pool_episode[:0]
            self.pool_target = self.pool_target[:0]
        ids = self.candidate_ids(store, targets)
        self.seen = int(store.n_episodes)
        chosen = self.choose(family, store, targets, ids, critic)
        if self.pool_size == 0:
            if chosen is None:
                return None
            rows, target, reward = chosen
            return transfer_batch(rows, target, reward, dense_rewards(family, target, rows, reward))
        return self.pooled(family, store, targets, chosen)

    def choose(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        targets: np.ndarray,
        ids: np.ndarray,
        critic: CriticView | None,
    ) -> tuple[Episodes, np.ndarray, np.ndarray] | None:
        """The candidates moved to another task: (episodes, target task, rewards there)."""
        window = self.recent(store, family)
        if len(window) == 0 or len(ids) == 0:
            return None
        candidates = store.episodes(ids, int(family.max_path_length), TRAJ_FIELDS)
        if str(self.cfg.candidates) == "all":  # train tasks' trajectories only
            candidates = candidates.take(np.flatnonzero(np.isin(candidates.source, targets)))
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
            key = advantages(
                per_step[:, :n],
                candidates.data["obs"][:, 0],
                targets,
                critic,
                str(self.cfg.start_value),
            )
        choice = air_choice(returns[:n], returns[n:], own, key)
        moved = targets[choice] != candidates.source
        if self.min_return is not None:  # nothing to learn from: not transferred
            moved &= returns[np.arange(n), choice] > self.min_return
        moved_at = np.flatnonzero(moved)
        if len(moved_at) == 0:
            return None
        return (
            candidates.take(moved_at),
            targets[choice[moved_at]],
            per_step[choice[moved_at], moved_at],
        )

    def pooled(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        targets: np.ndarray,
        chosen: tuple[Episodes, np.ndarray, np.ndarray] | None,
    ) -> TransferBatch | None:
        """Append this selection's choices to their targets' pools (a trajectory is pooled
        once: a newer choice replaces an older one), drop what the store no longer holds,
        keep each target's `pool_size` newest; D_j = the pool of every target in `targets`."""
        ep, tgt = self.pool_episode, self.pool_target
        if chosen is not None:
            rows, target, _ = chosen
            new = np.asarray(rows.seq, dtype=np.int64)
            old = ~np.isin(ep, new)
            ep = np.concatenate([ep[old], new])
            tgt = np.concatenate([tgt[old], np.asarray(target, dtype=np.int64)])
        stored = np.isin(ep, store.recent_episodes(int(store.n_episodes)))
        ep, tgt = ep[stored], tgt[stored]
        keep = fifo_keep(tgt, self.pool_size)
        self.pool_episode, self.pool_target = ep[keep], tgt[keep]
        here = np.flatnonzero(np.isin(self.pool_target, targets))
        if len(here) == 0:
            return None
        rows = store.episodes(self.pool_episode[here], int(family.max_path_length), TRAJ_FIELDS)
        target = self.pool_target[here]
        reward = step_rewards(family, target, rows)
        return transfer_batch(rows, target, reward, dense_rewards(family, target, rows, reward))


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Relabeler] = AIRRelabel
