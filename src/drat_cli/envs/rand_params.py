"""The rand_param_envs dynamics randomisation, ported to the `mujoco` bindings.

Every element of every randomised array gets its own multiplier `base ** U(-L, L)`
(`L = log_scale_limit`): `body_mass`, `body_inertia` and `geom_friction` use base 1.5,
`dof_damping` base 1.3. Multipliers always apply to the *nominal* values (copied once from
the freshly compiled model: the new bindings hand out views, not copies), so setting task A
and then task B leaves exactly nominal × B. `mj_setConst` then refreshes the constants
derived from mass and inertia (`body_subtreemass`, `dof_M0`, `*_invweight0`, ...); it
clobbers `data.qpos`, so callers reset the state afterwards.

Sampling (family side) and applying (backend side) live together so that the two cannot
disagree about field names or shapes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

PARAM_BASES: dict[str, float] = {
    "body_mass": 1.5,
    "body_inertia": 1.5,
    "dof_damping": 1.3,
    "geom_friction": 1.5,
}


def nominal_params(model: Any) -> dict[str, np.ndarray]:
    """Copies of the randomised fields of a compiled `mujoco.MjModel` (views would alias)."""
    return {name: np.array(getattr(model, name), dtype=np.float64) for name in PARAM_BASES}


def sample_multipliers(
    nominal: dict[str, np.ndarray], n: int, rng: np.random.Generator, log_scale_limit: float
) -> dict[str, np.ndarray]:
    """`n` tasks' multiplier arrays, each `[n, *field.shape]`, drawn element-wise."""
    lim = float(log_scale_limit)
    return {
        name: np.power(base, rng.uniform(-lim, lim, size=(n, *nominal[name].shape)))
        for name, base in PARAM_BASES.items()
    }


def multiplier_ranges(log_scale_limit: float) -> dict[str, tuple[float, float]]:
    """Closed range of each field's multiplier, for docs, `describe()` and tests."""
    lim = float(log_scale_limit)
    return {name: (base**-lim, base**lim) for name, base in PARAM_BASES.items()}


def apply_params(
    model: Any,
    data: Any,
    nominal: dict[str, np.ndarray],
    multipliers: dict[str, np.ndarray],
) -> None:
    """Write nominal × multipliers into a native model in place, then `mj_setConst`.

    `multipliers` holds one task's arrays (no task axis). `data.qpos` is overwritten by
    `mj_setConst`; reset the state before stepping.
    """
    import mujoco

    for name in PARAM_BASES:
        getattr(model, name)[...] = nominal[name] * multipliers[name]
    mujoco.mj_setConst(model, data)


def describe_params(log_scale_limit: float) -> str:
    """The varying fields with their rule and multiplier range, on one line."""
    lim = float(log_scale_limit)
    parts = [
        f"{name} x {PARAM_BASES[name]}^U(-{lim:g}, {lim:g}) in [{lo:.3f}, {hi:.3f}]"
        for name, (lo, hi) in multiplier_ranges(lim).items()
    ]
    return "; ".join(parts) + " (every element independently, on the nominal values)"
