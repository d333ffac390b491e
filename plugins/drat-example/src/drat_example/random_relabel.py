"""`random`: relabel each task's latest trajectory to a random other train task.

A relabeler reads trajectories from the base's one trajectory store (its replay buffers)
through the store's episode index, and once per iteration `select` returns a
`TransferBatch`: trajectories, their source tasks, the target task each is moved to, and
its rewards recomputed under that target with the family's vectorised reward (one call
for the whole batch).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from drat_cli.plugin import (
    Batch,
    CriticView,
    EpisodeStore,
    TaskFamily,
    TransferBatch,
    TransferMode,
)


@dataclass
class RandomRelabelConfig:
    name: str = "random"
    copies: int = 1  # relabelled copies of each task's latest trajectory


class RandomRelabel:
    Config = RandomRelabelConfig
    name = "random"
    mode = TransferMode.TRANSFER  # D_j go into task j's critic batch with the value target

    def __init__(self, cfg: RandomRelabelConfig | None = None) -> None:
        self.cfg = cfg or RandomRelabelConfig()

    def check_family(self, family: TaskFamily) -> None:
        del family  # any family will do

    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None,
    ) -> TransferBatch | None:
        ids = store.latest_episodes(np.asarray(train_ids), 1)  # one per task, tasks ascending
        if len(ids) < 2:
            return None
        ep = store.episodes(np.repeat(ids, int(self.cfg.copies)), family.max_path_length)
        sources = ep.source
        targets = np.array([rng.choice([t for t in train_ids if t != s]) for s in sources])
        d = ep.data
        tid = targets[:, None]
        reward = family.reward(tid, d["state"], d["action"], d["next_state"])
        dense = family.reward(tid, d["state"], d["action"], d["next_state"], dense=True)
        return TransferBatch(
            obs=d["obs"],
            action=d["action"],
            pre_tanh_action=d["pre_tanh_action"],
            next_obs=d["next_obs"],
            state=d["state"],
            next_state=d["next_state"],
            reward=np.where(ep.valid, reward, 0.0).astype(np.float32),
            dense_reward=np.where(ep.valid, dense, 0.0).astype(np.float32),
            terminal=d["terminal"] & ep.valid,
            behaviour_logp=d["behaviour_logp"],
            valid=ep.valid,
            source_task=sources,
            target_task=targets,
        )

    def transform_batch(
        self, context: Batch, batch: Batch, rng: np.random.Generator, generator: torch.Generator
    ) -> None:
        del context, batch, rng, generator  # only hindsight relabelers rewrite batches

    def state_dict(self) -> dict[str, Any]:
        return {}  # nothing of its own: the trajectories live in the base's store

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state
