"""The `none` relabeler: no sample transfer, i.e. plain PEARL."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drat_cli.api import CriticView, EpisodeStore, TaskFamily, TransferMode
from drat_cli.relabel.episodes import RelabelerDefaults


@dataclass
class NoRelabelConfig:
    name: str = "none"


class NoRelabel(RelabelerDefaults):
    """Selects nothing: a base with this relabeler is the plain base."""

    Config = NoRelabelConfig
    name = "none"
    mode = TransferMode.NONE

    def __init__(self, cfg: NoRelabelConfig | None = None) -> None:
        self.cfg = cfg or NoRelabelConfig()

    def select(
        self,
        family: TaskFamily,
        store: EpisodeStore,
        train_ids: np.ndarray,
        rng: np.random.Generator,
        critic: CriticView | None,
    ) -> None:
        return None
