"""`htr`: Hindsight Task Relabelling, single-episode relabelling (docs/design.md, relabelers).

Each iteration `select` draws a pool of `pool_size` stored trajectories from the window of
the `cache_size` most recent ones and makes each a task of its own: the goal it achieved
(by default at its final state) becomes its hindsight goal and its rewards (family and
dense) are recomputed under that goal. When the base draws a meta-batch, `transform_batch`
turns each slot into one of these episodes with probability `relabel_prob` and uses the
episode as both its context and its RL batch (a batch transform, as a hindsight replay
buffer relabels when it is sampled; the base never sees it).

The HTR paper samples from the whole replay buffer; the pool here comes from the most
recent `cache_size` trajectories, which keeps the pool on-policy-ish. Needs a goal family
(`goal_from_state` and `reward_for_goals`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, cast

import numpy as np
import torch

from drat_cli.api import (
    Batch,
    CriticView,
    EpisodeStore,
    GoalFamily,
    Relabeler,
    TaskFamily,
    TransferBatch,
    TransferMode,
)
from drat_cli.relabel.episodes import StoreRelabeler, transfer_batch


@dataclass
class HTRRelabelConfig:
    name: str = "htr"
    cache_size: int = 500  # recent trajectories (all train tasks) the pool is drawn from
    relabel_prob: float = 0.5  # chance a meta-batch slot becomes a hindsight task
    pool_size: int = 64  # hindsight episodes built per iteration
    goal_from: str = "final"  # final: goal of the last reached state; random: of any reached

    RANGES: ClassVar[dict[str, str]] = {
        "cache_size": ">= 1",
        "relabel_prob": "[0, 1]",
        "pool_size": ">= 1",
        "goal_from": "{final, random}",
    }


def check_goal_family(family: Any) -> GoalFamily:
    """HTR needs goals it can read off states and rewards it can compute for any goal."""
    goals = getattr(getattr(family, "tasks", None), "goals", None)
    has_goals = goals is not None and np.ndim(goals) == 2 and np.shape(goals)[1] > 0
    if not (
        has_goals
        and callable(getattr(family, "goal_from_state", None))
        and callable(getattr(family, "reward_for_goals", None))
    ):
        raise ValueError(
            f"relabeler htr needs a goal family (goals, goal_from_state, reward_for_goals); "
            f"env {getattr(family, 'name', type(family).__name__)!r} has no goals. "
            f"Use another relabeler (return, air, hfr) for it."
        )
    return cast(GoalFamily, family)


def pool_tensors(batch: TransferBatch) -> dict[str, torch.Tensor]:
    """The pool as float32 / bool tensors `[M, T]`, with each episode's length (at least 1)."""
    out = batch.tensors()
    out["length"] = out["valid"].sum(-1).clamp_min(1)
    return out


class HTRRelabel(StoreRelabeler):
    """A pool of hindsight episodes, each relabelled to the goal it reached."""

    Config = HTRRelabelConfig
    name = "htr"
    mode = TransferMode.HINDSIGHT

    def __init__(self, cfg: Any = None) -> None:
        super().__init__(cfg)
        self.pool: dict[str, torch.Tensor] | None = None  # this iteration's, from `select`

    def check_family(self, family: TaskFamily) -> None:
        """Fail at build time, with the family's name, when it has no goals to relabel."""
        check_goal_family(family)

    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None = None,
    ) -> TransferBatch | None:
        """The pool: one `reward_for_goals` call per reward kind for all its episodes."""
        self.pool = None
        goal_family = check_goal_family(family)
        ids = store.recent_episodes(self.window)
        if len(ids) == 0:
            return None
        size = int(self.cfg.pool_size)
        pick = rng.choice(len(ids), size=size, replace=len(ids) < size)
        rows = store.episodes(ids[pick], int(family.max_path_length))
        if self.cfg.goal_from == "final":
            t = rows.length - 1
        else:
            t = rng.integers(0, rows.length)
        d = rows.data
        reached = d["next_state"][np.arange(len(rows)), t]
        goals = np.asarray(goal_family.goal_from_state(reached), dtype=np.float64)
        g = goals[:, None, :]
        reward = goal_family.reward_for_goals(g, d["state"], d["action"], d["next_state"])
        reward = np.broadcast_to(np.asarray(reward, dtype=np.float64), rows.valid.shape)
        if family.sparse:
            dense = goal_family.reward_for_goals(
                g, d["state"], d["action"], d["next_state"], dense=True
            )
            dense = np.broadcast_to(np.asarray(dense, dtype=np.float64), rows.valid.shape)
        else:
            dense = reward
        target = np.full(len(rows), -1, dtype=np.int64)
        batch = transfer_batch(rows, target, reward, dense, goal=goals)
        self.pool = pool_tensors(batch)
        return batch

    def transform_batch(
        self, context: Batch, batch: Batch, rng: np.random.Generator, generator: torch.Generator
    ) -> None:
        """With probability `relabel_prob` a meta-batch slot becomes one pool episode, used for
        both its context and its RL batch: every field of both is rewritten in place with
        uniformly drawn steps of that episode (rewards are the episode's hindsight rewards)."""
        pool = self.pool
        if pool is None:
            return
        prob = float(self.cfg.relabel_prob)
        n_slots = next(iter(context.values())).shape[0]
        chosen = np.flatnonzero(rng.random(n_slots) < prob)
        if len(chosen) == 0:
            return
        ep = torch.from_numpy(rng.integers(0, pool["length"].shape[0], size=len(chosen)))
        lengths = pool["length"][ep].to(torch.float64)
        slots = torch.from_numpy(chosen)
        e = ep[:, None]
        for fields in (context, batch):
            size = next(iter(fields.values())).shape[1]
            u = torch.rand((len(chosen), size), generator=generator, dtype=torch.float64)
            t = (u * lengths[:, None]).long()
            for name, x in fields.items():
                x[slots] = pool[name][e, t]


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Relabeler] = HTRRelabel
