"""DRaT's sample transfer, usable by any base (docs/design.md)."""

from drat_cli.transfer.component import SampleTransfer, TransferSettings

__all__ = ["SampleTransfer", "TransferSettings"]
