"""The `none` relabeler: no sample transfer, i.e. plain PEARL."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from drat_cli.api import Batch, CriticView, EpisodeStore, TaskFamily, TransferMode


@dataclass
class NoRelabelConfig:
    name: str = "none"


class NoRelabel:
    """Selects nothing: a base with this relabeler is the plain base."""

    Config = NoRelabelConfig
    name = "none"
    mode = TransferMode.NONE

    def __init__(self, cfg: NoRelabelConfig | None = None) -> None:
        self.cfg = cfg or NoRelabelConfig()

    def check_family(self, family: TaskFamily) -> None:
        del family

    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None,
    ) -> None:
        return None

    def transform_batch(
        self, context: Batch, batch: Batch, rng: np.random.Generator, generator: torch.Generator
    ) -> None:
        del context, batch, rng, generator

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state
