"""Task families: models, task samplers and reward functions (backend-free).

`make_gymnasium_env` is re-exported lazily so that importing this package stays cheap
(it would otherwise import Gymnasium).
"""

from __future__ import annotations

from typing import Any

__all__ = ["make_gymnasium_env"]


def __getattr__(name: str) -> Any:
    if name == "make_gymnasium_env":
        from drat_cli.envs.gymnasium_adapter import make_gymnasium_env

        return make_gymnasium_env
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
