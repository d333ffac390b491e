"""`random`: relabel each task's latest trajectory to a random other train task.

A relabeler sees every collected train trajectory through `observe`, and once per
iteration `select` returns a `TransferBatch`: trajectories, their source tasks, the target
task each is moved to, and its rewards recomputed under that target with the family's
vectorised reward (one call for the whole batch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from drat_cli.api import TransferBatch

FIELDS = (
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


@dataclass
class RandomRelabelConfig:
    name: str = "random"
    copies: int = 1  # relabelled copies of each task's latest trajectory


class RandomRelabel:
    Config = RandomRelabelConfig
    name = "random"
    mode = "transfer"  # D_j go into task j's critic batch with the chosen value target

    def __init__(self, cfg: RandomRelabelConfig | None = None) -> None:
        self.cfg = cfg or RandomRelabelConfig()
        self.latest: dict[int, dict[str, np.ndarray]] = {}

    def observe(self, task: int, path: dict[str, np.ndarray]) -> None:
        self.latest[int(task)] = {k: np.array(path[k]) for k in FIELDS}

    def select(self, family, train_ids, rng, critic):
        sources = sorted(t for t in self.latest if t in set(np.asarray(train_ids).tolist()))
        if len(sources) < 2:
            return None
        sources = np.repeat(sources, int(self.cfg.copies))
        targets = np.array([rng.choice([t for t in train_ids if t != s]) for s in sources])
        T = family.max_path_length
        batch = {}
        for k in FIELDS:
            first = self.latest[int(sources[0])][k]
            out = np.zeros((len(sources), T, *first.shape[1:]), dtype=first.dtype)
            for i, s in enumerate(sources):
                arr = self.latest[int(s)][k]
                out[i, : len(arr)] = arr
            batch[k] = out
        valid = np.zeros((len(sources), T), dtype=bool)
        for i, s in enumerate(sources):
            valid[i, : len(self.latest[int(s)]["obs"])] = True
        tid = targets[:, None]
        batch["reward"] = family.reward(tid, batch["state"], batch["action"], batch["next_state"])
        batch["dense_reward"] = family.reward(
            tid, batch["state"], batch["action"], batch["next_state"], dense=True
        )
        return TransferBatch(
            **batch, valid=valid, source_task=np.asarray(sources), target_task=targets
        )

    def state_dict(self) -> dict:
        return {
            str(t): {k: torch.from_numpy(v) for k, v in p.items()} for t, p in self.latest.items()
        }

    def load_state_dict(self, state: dict) -> None:
        self.latest = {int(t): {k: v.numpy() for k, v in p.items()} for t, p in state.items()}
