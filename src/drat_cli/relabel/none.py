"""The `none` relabeler: no sample transfer, i.e. plain PEARL."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class NoRelabelConfig:
    name: str = "none"


class NoRelabel:
    """Selects nothing; a base skips transfer entirely when `transfers` is False."""

    Config = NoRelabelConfig
    name = "none"
    transfers = False

    def __init__(self, cfg: NoRelabelConfig | None = None) -> None:
        self.cfg = cfg or NoRelabelConfig()

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
