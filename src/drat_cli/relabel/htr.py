"""`htr`: Hindsight Task Relabelling, single-episode relabelling (SPEC §4, baselines §1).

Each iteration `select` draws a pool of `pool_size` cached trajectories and makes each a
task of its own: the goal it achieved (by default at its final state) becomes its
hindsight goal and its rewards (family and dense) are recomputed under that goal. The base
turns a meta-batch slot into one of these episodes with probability `relabel_prob` and
uses the episode as both context and RL batch (api.Relabeler, mode "hindsight").

The HTR paper samples from the whole replay buffer; the pool here comes from the cache of
the most recent `cache_size` trajectories, which keeps checkpoints small and the pool
on-policy-ish. Needs a goal family (`goal_from_state` and `reward_for_goals`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from drat_cli.api import CriticView, TransferBatch
from drat_cli.relabel.cache import CachedRelabeler, transfer_batch

GOAL_FROM = ("final", "random")


@dataclass
class HTRRelabelConfig:
    name: str = "htr"
    cache_size: int = 500  # recent trajectories (all train tasks) the pool is drawn from
    relabel_prob: float = 0.5  # read by the base: chance a meta-batch slot is a hindsight task
    pool_size: int = 64  # hindsight episodes built per iteration
    goal_from: str = "final"  # final: goal of the last reached state; random: of any reached

    RANGES: ClassVar[dict[str, str]] = {
        "cache_size": ">= 1",
        "relabel_prob": "[0, 1]",
        "pool_size": ">= 1",
        "goal_from": "{final, random}",
    }


def check_goal_family(family: Any) -> None:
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


class HTRRelabel(CachedRelabeler):
    """A pool of hindsight episodes, each relabelled to the goal it reached."""

    Config = HTRRelabelConfig
    name = "htr"
    mode = "hindsight"

    def __init__(self, cfg: Any = None) -> None:
        super().__init__(cfg)
        c = self.cfg
        if str(c.goal_from) not in GOAL_FROM:
            raise ValueError(
                f"relabel.goal_from={c.goal_from!r} is not valid; valid: {', '.join(GOAL_FROM)}."
            )
        if int(c.pool_size) < 1:
            raise ValueError(f"relabel.pool_size must be at least 1 (got {c.pool_size}).")
        if not 0.0 <= float(c.relabel_prob) <= 1.0:
            raise ValueError(f"relabel.relabel_prob must lie in [0, 1] (got {c.relabel_prob}).")

    def check_family(self, family: Any) -> None:
        """Fail at build time, with the family's name, when it has no goals to relabel."""
        check_goal_family(family)

    def select(
        self,
        family: Any,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None = None,
    ) -> TransferBatch | None:
        """The pool: one `reward_for_goals` call per reward kind for all its episodes."""
        self.prepare(family)
        check_goal_family(family)
        slots = self.cache.ring_slots()
        if len(slots) == 0:
            return None
        size = int(self.cfg.pool_size)
        pick = rng.choice(len(slots), size=size, replace=len(slots) < size)
        rows = self.cache.ring.rows(slots[pick])
        if self.cfg.goal_from == "final":
            t = rows.length - 1
        else:
            t = rng.integers(0, rows.length)
        d = rows.data
        reached = d["next_state"][np.arange(len(rows)), t]
        goals = np.asarray(family.goal_from_state(reached), dtype=np.float64)
        g = goals[:, None, :]
        reward = family.reward_for_goals(g, d["state"], d["action"], d["next_state"])
        reward = np.broadcast_to(np.asarray(reward, dtype=np.float64), rows.valid.shape)
        if getattr(family, "sparse", False):
            dense = family.reward_for_goals(g, d["state"], d["action"], d["next_state"], dense=True)
            dense = np.broadcast_to(np.asarray(dense, dtype=np.float64), rows.valid.shape)
        else:
            dense = reward
        target = np.full(len(rows), -1, dtype=np.int64)
        return transfer_batch(rows, target, reward, dense, goal=goals)
