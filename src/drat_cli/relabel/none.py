"""The `none` relabeler: no sample transfer, i.e. plain PEARL."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class NoRelabelConfig:
    name: str = "none"


class NoRelabel:
    """Selects nothing: a base with this relabeler is the plain base."""

    Config = NoRelabelConfig
    name = "none"
    mode = "none"

    def __init__(self, cfg: NoRelabelConfig | None = None) -> None:
        self.cfg = cfg or NoRelabelConfig()

    def observe(self, task: int, path: dict) -> None:
        pass

    def select(self, family, train_ids, rng, critic) -> None:
        return None

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
