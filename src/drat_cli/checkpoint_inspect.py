"""What a checkpoint that `torch.load(weights_only=True)` refuses holds, without running it.

torch names the refused global (`numpy._core.multiarray._reconstruct`) but not where in
the checkpoint it sits, and so not which component wrote it. This reads the file with an
unpickler that resolves only the globals a weights-only load allows and replaces every
other one by an inert placeholder: nothing of the file's own code runs (placeholders are
never called into the real function or class), and the placeholders' paths in the loaded
tree name the entries at fault.
"""

from __future__ import annotations

import pickle
import types
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

# where each component's state sits in a checkpoint (the bases keep the transfer's state
# under `transfer`), most specific first
COMPONENTS = (
    ("base.transfer.relabeler", "the relabeler's state"),
    ("base.transfer.target", "the value target's state"),
    ("base.transfer", "the transfer component's state"),
    ("base", "the base's state"),
)


class Refused:
    """Stands for a global a weights-only load refuses; calling it makes a `RefusedValue`."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __call__(self, *args: Any, **kwargs: Any) -> RefusedValue:
        return RefusedValue(self.name)


class RefusedValue:
    """What a refused global would have built; takes any state and keeps none of it."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __setstate__(self, state: Any) -> None:
        del state


def _allowed() -> dict[str, Any]:
    from torch import _weights_only_unpickler

    allowed = dict(_weights_only_unpickler._get_allowed_globals())
    allowed.update(_weights_only_unpickler._get_user_allowed_globals())
    return allowed


class InertUnpickler(pickle.Unpickler):
    """Resolves the globals weights-only loading allows; every other one is `Refused`."""

    allowed: dict[str, Any] = {}

    def find_class(self, module: str, name: str) -> Any:
        key = f"{module}.{name}"
        if key in self.allowed:
            return self.allowed[key]
        return Refused(key)


def refused_entries(path: str | Path) -> tuple[Any, list[tuple[str, str]]]:
    """The file's `format` marker (None: none) and (dotted path, refused global) of every
    entry a weights-only load of `path` refuses; empty when it cannot be read this way."""
    try:
        InertUnpickler.allowed = _allowed()
    except (ImportError, AttributeError):  # torch moved its private list: no details
        return None, []
    module = types.SimpleNamespace(
        Unpickler=InertUnpickler, load=pickle.load, __name__="drat_inert_pickle"
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tree = torch.load(path, map_location="cpu", weights_only=False, pickle_module=module)
    except Exception:  # an unreadable file: the caller reports torch's own reason
        return None, []
    marker = tree.get("format") if isinstance(tree, Mapping) else None
    return marker, _walk(tree, "")


def _walk(tree: Any, prefix: str) -> list[tuple[str, str]]:
    if isinstance(tree, (Refused, RefusedValue)):
        return [(prefix or "(top level)", tree.name)]
    out: list[tuple[str, str]] = []
    if isinstance(tree, Mapping):
        for key, value in tree.items():
            out.extend(_walk(value, f"{prefix}.{key}" if prefix else str(key)))
    elif isinstance(tree, (list, tuple)):
        for i, value in enumerate(tree):
            out.extend(_walk(value, f"{prefix}[{i}]"))
    return out


def component_of(path: str) -> str:
    """Which component's state a dotted checkpoint path lies in."""
    for prefix, what in COMPONENTS:
        if path == prefix or path.startswith((prefix + ".", prefix + "[")):
            return what
    return "the checkpoint's own entries"
