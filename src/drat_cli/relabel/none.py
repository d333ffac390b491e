"""The `none` relabeler: no sample transfer, i.e. plain PEARL."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from drat_cli.api import CriticView, EpisodeStore, Relabeler, TaskFamily, TransferMode
from drat_cli.relabel.episodes import RelabelerDefaults


@dataclass
class NoRelabelConfig:
    name: str = "none"


class NoRelabel(RelabelerDefaults):
    """Selects nothing: a base with this relabeler is the plain base."""

    Config: ClassVar[type] = NoRelabelConfig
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


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Relabeler] = NoRelabel
