"""`run.device`: where a base's networks, the batches they train on, the dynamics ensemble
and the value targets live (every built-in base: pearl, maml, mql).

Collection keeps the simulator on the host; only the networks' forward and backward passes
move. Random numbers are always drawn from the run's CPU generators and then moved, so a
CPU run is bit for bit what it was before devices existed, and a CUDA run draws the same
streams (its arithmetic still differs: determinism is promised on CPU only).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, TypeVar

import torch

DEVICES = ("auto", "cpu", "cuda")
T = TypeVar("T")


def resolve_device(name: str) -> torch.device:
    """`auto` is cuda when torch sees a GPU, else cpu; `cuda` without one is a clear error."""
    name = str(name)
    if name not in DEVICES:
        raise ValueError(f"run.device={name!r} is not valid; valid values: {', '.join(DEVICES)}.")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"run.device=cuda, but this torch ({torch.__version__}) sees no CUDA device (a CPU "
            "build, or no GPU on this machine). Install a CUDA build of torch on a GPU "
            "machine, or use run.device=cpu (or auto)."
        )
    return torch.device(name)


def to_device(tree: T, device: torch.device) -> T:
    """Tensors in a (nested) dict, list, tuple or dataclass moved to `device`; a no-op on
    their own device, so CPU runs keep their very tensors."""
    if isinstance(tree, torch.Tensor):
        return tree.to(device)  # type: ignore[return-value]
    if dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        moved = {f.name: to_device(getattr(tree, f.name), device) for f in dataclasses.fields(tree)}
        return dataclasses.replace(tree, **moved)
    if isinstance(tree, Mapping):
        return type(tree)({k: to_device(v, device) for k, v in tree.items()})  # type: ignore[call-arg]
    if isinstance(tree, (list, tuple)):
        return type(tree)(to_device(v, device) for v in tree)
    return tree


def randn_like_on(shape: Any, generator: Any, like: torch.Tensor) -> torch.Tensor:
    """N(0, 1) draws from a CPU generator, placed where `like` lives (with its dtype)."""
    return torch.randn(shape, generator=generator, dtype=like.dtype).to(like.device)
