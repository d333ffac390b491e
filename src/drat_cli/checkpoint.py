"""Checkpoints: atomic writes, `torch.load(weights_only=True)` reads, a format version.

A checkpoint is a dict of tensors and plain Python values only, so it loads without
unpickling arbitrary objects. It embeds the resolved config as YAML text, which is all
`drat eval` needs to rebuild the agent.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

FORMAT = "drat-checkpoint"
FORMAT_VERSION = 2  # 2: one trajectory store, the transfer state inside the base's


class CheckpointError(Exception):
    """A file that is not a readable drat checkpoint of a supported version."""


def save(path: str | Path, payload: dict[str, Any]) -> None:
    """Write `payload` to `path` atomically: a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": FORMAT, "format_version": FORMAT_VERSION, **payload}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(data, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint, turning every way a file can be wrong into one clear error."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist.")
    if path.is_dir():
        raise CheckpointError(
            f"{str(path)!r} is a folder; pass a checkpoint file such as "
            f"{str(path / 'checkpoints' / 'latest.pt')!r}."
        )
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a bad file; all mean the same here
        raise CheckpointError(
            f"{str(path)!r} is not a readable drat checkpoint (truncated or a different kind of "
            f"file): {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(
            f"{str(path)!r} is a torch file but not a drat checkpoint (no '{FORMAT}' marker)."
        )
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{str(path)!r} has checkpoint format version {version}; this drat reads version "
            f"{FORMAT_VERSION}."
        )
    return data
