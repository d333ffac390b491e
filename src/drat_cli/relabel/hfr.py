"""`hfr`: Hindsight Foresight Relabeling, `hfr-q` (docs/design.md, relabelers).

For every stored trajectory τ new since the last `select`: with probability `original_prob` it is
kept for its own task only (not transferred). Otherwise, for every train task k, the
utility U(τ, k) is the critic's mean min-Q over `utility_batch_size` start states of k with
z inferred from τ relabelled under k; log Z_k = logsumexp over `log_z_samples` contexts of
k's own data − log(log_z_samples); τ goes to k ~ softmax_k(U(τ, k) − log Z_k).

A trajectory is decided once, when `select` first sees it (HFR stores it once). What "goes
to k" means is `move`:
- `move: true` (default, TransferMode.MOVE; what HFR's authors' code does): τ moves to task
  k. `select` returns the trajectories newly decided for another task, with their episode
  ids and their rewards (and dense rewards) under k; the transfer component moves them in
  the store: out of τ's task's replay buffer and encoder buffer, into k's replay buffer (every
  other field as collected) and, if τ was in its own task's encoder buffer, k's encoder
  buffer (the rule a trajectory newly collected on k follows: encoder data when it comes
  from a phase that feeds the encoder, `Phase.to_encoder`). From then on τ is ordinary data
  of k (SAC's Q, V and policy batches, context) and no transferred row; it keeps its
  episode id, so it is never decided again.
- `move: false` (the earlier behaviour, TransferMode.TRANSFER): τ stays in its task's
  buffers; D_j is every trajectory of the window (the `cache_size` most recent) of another
  task whose decision is j, rebuilt each iteration like the other relabelers' transfer
  sets, and its rows join task j's critic (Q) batch only, with the value target's (td)
  targets.
All start states of task k in one select are the same draw, for U and log Z alike
(common random numbers: U − log Z then compares like with like). The coin comes first, so
kept trajectories cost no critic calls.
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
    transfer_batch,
)

KEPT = -1  # kept for its own task: not transferred


@dataclass
class HFRRelabelConfig:
    name: str = "hfr"
    cache_size: int = 500  # recent trajectories whose decisions make up D_j
    utility_batch_size: int = 64  # start states per utility (HFR's utility_batch_size)
    log_z_samples: int = 20  # contexts of each task's own data for log Z_k
    original_prob: float = 0.5  # chance a new trajectory stays with its own task only
    utility_chunk_size: int = 512  # most rows per critic.utility call (memory bound)
    # true: a trajectory decided for another task k moves there (k's replay and encoder
    # buffers, rewards under k), as HFR's authors' code stores it; false: it stays home and
    # joins k's critic batch as transferred rows (the behaviour before relabel.move existed)
    move: bool = True

    RANGES: ClassVar[dict[str, str]] = {
        **dict.fromkeys(
            ("cache_size", "utility_batch_size", "log_z_samples", "utility_chunk_size"), ">= 1"
        ),
        "original_prob": "[0, 1]",
        "move": "{True, False}",
    }


def log_softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    return x - m - np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True))


def logsumexp(x: np.ndarray, axis: int = -1) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    return np.squeeze(m, axis) + np.log(np.sum(np.exp(x - m), axis=axis))


def _pad(x: np.ndarray, length: int) -> np.ndarray:
    if x.shape[1] == length:
        return x
    out = np.zeros((x.shape[0], length, *x.shape[2:]), dtype=x.dtype)
    out[:, : x.shape[1]] = x
    return out


class HFRRelabel(StoreRelabeler):
    """HFR's task posterior sends each new trajectory to a task: moved there (MOVE), or in
    D_j, the recent trajectories of other tasks sent to j (TRANSFER, `relabel.move=false`)."""

    Config = HFRRelabelConfig
    name = "hfr"
    mode = TransferMode.MOVE  # the default; an instance's follows its relabel.move
    needs_q_critic = True  # the task posterior scores trajectories with Q under inferred z

    def __init__(self, cfg: Any = None) -> None:
        super().__init__(cfg)
        c = self.cfg
        if not isinstance(c.move, bool):  # a type: RANGES reads "False" (a string) as valid
            raise ValueError(f"relabel.move must be true or false (got {c.move!r}).")
        self.mode = TransferMode.MOVE if c.move else TransferMode.TRANSFER
        # decisions about the window's episodes, at slot `id % cache_size`: the episode id
        # decided there (-1: none yet), its task, the decision (KEPT or a task) and its
        # rewards under the decided task
        n = self.window
        self.decided = np.full(n, -1, dtype=np.int64)
        self.source = np.full(n, -1, dtype=np.int64)
        self.decision = np.full(n, KEPT, dtype=np.int64)
        self.target_reward = np.zeros((n, 0))

    # -- the task posterior -------------------------------------------------------------
    def task_log_probs(
        self,
        family: TaskFamily,
        targets: np.ndarray,
        rows: Episodes,
        per_step: np.ndarray,
        critic: CriticView,
    ) -> np.ndarray:
        """`[N, K]` log softmax_k(U(τ, k) − log Z_k) for the trajectories `rows`.

        `per_step[k, n, t]` holds the rows' rewards under task `targets[k]`.
        """
        c = self.cfg
        n_tasks, n_rows, samples = len(targets), len(rows), int(c.log_z_samples)
        start = np.asarray(critic.start_obs(targets, int(c.utility_batch_size)))  # [K, S, o]
        n_z = n_tasks * samples
        total = n_z + n_rows * n_tasks
        context_len = max(int(family.max_path_length), rows.valid.shape[1])
        chunk = int(c.utility_chunk_size)
        utility = np.empty(total, dtype=np.float64)
        for a in range(0, total, chunk):
            b = min(a + chunk, total)
            parts = []
            if a < n_z:  # log Z rows: task k's own data
                task_of = np.arange(a, min(b, n_z)) // samples
                own = critic.own_context(targets[task_of], int(family.max_path_length))
                obs = as_numpy(own["obs"])
                parts.append(
                    {
                        "obs": obs,
                        "action": as_numpy(own["action"]),
                        "reward": as_numpy(own["reward"]).reshape(obs.shape[:2]),
                        "next_obs": as_numpy(own["next_obs"]),
                        "mask": np.ones(obs.shape[:2], dtype=bool),
                        "task": task_of,
                    }
                )
            if b > n_z:  # (τ, k) rows: τ relabelled under k
                p = np.arange(max(a, n_z), b) - n_z
                i, k = p // n_tasks, p % n_tasks
                d = rows.data
                parts.append(
                    {
                        "obs": d["obs"][i],
                        "action": d["action"][i],
                        "reward": per_step[k, i],
                        "next_obs": d["next_obs"][i],
                        "mask": rows.valid[i],
                        "task": k,
                    }
                )
            x = {
                key: np.concatenate([_pad(part[key], context_len) for part in parts])
                for key in ("obs", "action", "reward", "next_obs", "mask")
            }
            task = np.concatenate([part["task"] for part in parts])
            u = critic.utility(
                x["obs"].astype(np.float32),
                x["action"].astype(np.float32),
                x["reward"].astype(np.float32),
                x["next_obs"].astype(np.float32),
                x["mask"].astype(bool),
                start[task].astype(np.float32),
            )
            utility[a:b] = as_numpy(u).reshape(-1)
        log_z = logsumexp(utility[:n_z].reshape(n_tasks, samples), axis=1) - np.log(samples)
        logits = utility[n_z:].reshape(n_rows, n_tasks) - log_z[None, :]
        return log_softmax(logits, axis=1)

    # -- select -------------------------------------------------------------------------
    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None = None,
    ) -> TransferBatch | None:
        """Decide the new trajectories (one reward call, chunked utility calls), then return
        every trajectory of the window decided for another task (TRANSFER), or only those
        of this call's decisions that go to another task, to be moved there (MOVE)."""
        ids = store.recent_episodes(self.window)
        if len(ids) == 0:
            return None
        horizon = int(family.max_path_length)
        if self.target_reward.shape[1] < horizon:
            self.target_reward = _pad(self.target_reward, horizon)
        targets = np.sort(np.asarray(train_ids, dtype=np.int64))
        slot = ids % self.window
        new = ids[self.decided[slot] != ids]
        if len(new):
            keep = rng.random(len(new)) < float(self.cfg.original_prob)
            at = new % self.window
            self.decided[at] = new
            self.decision[at[keep]] = KEPT
            move = new[~keep]
            if len(move):
                if critic is None:
                    raise ValueError("relabeler hfr needs the base's CriticView (got None).")
                rows = store.episodes(move, horizon, TRAJ_FIELDS)
                per_step = reward_matrix(family, targets, rows)  # [K, N, T]
                probs = np.exp(self.task_log_probs(family, targets, rows, per_step, critic))
                u = rng.random(len(move))
                k = np.minimum((np.cumsum(probs, axis=1) < u[:, None]).sum(1), len(targets) - 1)
                m = move % self.window
                self.decision[m] = targets[k]
                self.source[m] = rows.source
                self.target_reward[m] = per_step[k, np.arange(len(move))]
                if self.mode is TransferMode.MOVE:
                    return self._moves(family, rows, targets[k], per_step[k, np.arange(len(move))])
        if self.mode is TransferMode.MOVE:
            return None  # decided before: moved then, or kept
        d, src = self.decision[slot], self.source[slot]
        out = ids[(d >= 0) & (d != src)]
        if len(out) == 0:
            return None
        chosen = store.episodes(out, horizon, TRAJ_FIELDS)
        at = out % self.window
        target = self.decision[at]
        reward = self.target_reward[at]
        return transfer_batch(chosen, target, reward, dense_rewards(family, target, chosen, reward))

    def _moves(
        self, family: TaskFamily, rows: Episodes, target: np.ndarray, reward: np.ndarray
    ) -> TransferBatch | None:
        """The rows decided for another task than their own, with their rewards there."""
        go = np.flatnonzero(target != rows.source)
        if len(go) == 0:
            return None
        chosen, target, reward = rows.take(go), target[go], reward[go]
        return transfer_batch(chosen, target, reward, dense_rewards(family, target, chosen, reward))

    def state_dict(self) -> dict[str, Any]:
        return {
            "decided": torch.from_numpy(self.decided.copy()),
            "source": torch.from_numpy(self.source.copy()),
            "decision": torch.from_numpy(self.decision.copy()),
            "target_reward": torch.from_numpy(self.target_reward.copy()),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        saved = int(state["decided"].shape[0])
        if saved != self.window:
            raise ValueError(
                f"relabeler hfr state was saved with cache_size {saved}; this run has "
                f"{self.window}."
            )
        self.decided = as_numpy(state["decided"]).astype(np.int64)
        self.source = as_numpy(state["source"]).astype(np.int64)
        self.decision = as_numpy(state["decision"]).astype(np.int64)
        self.target_reward = as_numpy(state["target_reward"]).astype(np.float64)


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Relabeler] = HFRRelabel
