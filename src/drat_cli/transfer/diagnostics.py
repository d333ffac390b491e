"""A value target's diagnostics as the floats progress.csv holds.

A diagnostic is a Python number, a numpy scalar, or a 0-d (one-element) tensor or array;
each becomes a float. NaN is allowed (a quantity undefined this iteration); ±inf and any
other type are refused with an error naming the plugin and the key, since they would be
written as text (`tensor(8.)`) that plots cannot read. A key the target does not declare
in `metrics` (the keys of both `targets`' and `dynamics_weights`' diagnostics) is written
all the same, with a one-time warning (docs/plugins.md).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from drat_cli import discovery


def as_float(value: Any) -> float | None:
    """`value` as a float, or None when it is not a single number."""
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, (int, float, np.integer, np.floating, np.bool_)):
        return float(value)
    try:
        import torch

        if isinstance(value, torch.Tensor):
            return float(value.detach().cpu().reshape(-1)[0]) if value.numel() == 1 else None
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    if isinstance(value, np.ndarray) and value.size == 1:
        return float(value.reshape(-1)[0])
    return None


def diagnostic_floats(
    values: Mapping[str, Any],
    where: str,
    target: str,
    declared: frozenset[str],
    warned: set[str],
) -> dict[str, float]:
    """`values` (what the target's `where` returned) as floats; see the module docstring."""
    out: dict[str, float] = {}
    for key, value in values.items():
        x = as_float(value)
        if x is None or math.isinf(x):
            what = type(value).__name__
            shape = getattr(value, "shape", None)
            if shape is not None:
                what += f" of shape {tuple(shape)}"
            raise discovery.PluginError(
                f"{discovery.label('targets', target)} reported the diagnostic {key!r} from "
                f"{where} as {value!r} ({what}); a diagnostic must be one finite number or "
                "NaN (a Python float or int, a numpy scalar, or a one-element tensor), since "
                "progress.csv and the plots read numbers."
            )
        if key not in declared and key not in warned:
            warned.add(key)
            warnings.warn(
                f"{discovery.label('targets', target)} reports the diagnostic {key!r}, which "
                "its `metrics` does not declare; it is written to progress.csv all the same "
                "(declare it so that displays and plots know it).",
                UserWarning,
                stacklevel=2,
            )
        out[str(key)] = x
    return out
