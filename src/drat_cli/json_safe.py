"""JSON that is always valid: NaN and ±inf written as null (eval.json, estimate.json,
summary.json)."""

from __future__ import annotations

import math
from typing import Any


def json_safe(value: Any) -> Any:
    """`value` with every non-finite float (NaN, ±inf) replaced by None, through dicts,
    lists and tuples (tuples become lists), for `json.dumps(..., allow_nan=False)`."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value
