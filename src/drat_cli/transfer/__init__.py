"""DRaT's sample transfer, usable by any base (docs/design.md).

`TransferSettings` (the run config's `transfer:` section) imports without torch, so that
config composition can read it; `SampleTransfer` is imported when it is first used."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from drat_cli.transfer.settings import TransferSettings

if TYPE_CHECKING:
    from drat_cli.transfer.component import SampleTransfer

__all__ = ["SampleTransfer", "TransferSettings"]


def __getattr__(name: str) -> Any:
    if name == "SampleTransfer":
        from drat_cli.transfer.component import SampleTransfer

        return SampleTransfer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
