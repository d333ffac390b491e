"""`is` (IST): per-decision IS, `V_IS(s_t) = ρπ(t) [r_j(t) + γ w_d(t) V_IS(s_{t+1})]`.

The DR recursion without its control variate (V, Q). The critic target of step t is
`r_j(t) + γ w_d(t) V_IS(s_{t+1})`, the same form as `dr` and `drae`.

Which dynamics weight: the paper's IST "uses the IS estimator instead of our DRaE, while
keeping all the other settings the same as in DRaT" (Sec. 5.2), that is the same
weights. We therefore default to DRaT's weights (`dynamics_weight: drae`: clipped
p^j / N(σ) with ρ_l from Eq. 10, where V_IS(s_{t+1}) stands in for Ṽ_DR(s_{t+1}) in the
denominator); `direct` uses the unclipped ratio p^j / p^i of `dr`, `none` uses w_d = 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from drat_cli.api import ValueTarget
from drat_cli.targets.drae import RecursiveTarget
from drat_cli.targets.estimators import PreparedWindows, is_values


@dataclass
class ISConfig:
    """Keys under `target:` for `is`."""

    name: str = "is"
    horizon: int = 20  # window length H of the recursion (full trajectories when H >= T)
    dynamics_weight: str = "drae"  # drae (as DRaT, the paper's IST) | direct (as dr) | none
    sigma: float | None = None  # drae weights: reference std σ; None = smallest predicted std
    rho_max: float | None = 1.0  # drae weights: upper clip of w_d; None (null): none
    log_ratio: str = "joint"  # joint | per_dim (log ratio divided by the state dim)
    max_log_rho_pi: float = 3.0  # ρπ = exp(min(log π − log μ, this)) keeps ρπ ≤ e^3 ≈ 20
    max_log_w_d: float = 10.0  # direct weights: numerical guard |log w_d| ≤ this
    max_abs_value: float = 1e6  # numerical guard: estimates and targets clamped to ±this

    RANGES: ClassVar[dict[str, str]] = {
        "horizon": ">= 1",
        "dynamics_weight": "{drae, direct, none}",
        "sigma": "> 0",
        "rho_max": "> 0",
        "log_ratio": "{joint, per_dim}",
        "max_log_rho_pi": ">= 0",
        "max_log_w_d": ">= 0",
        "max_abs_value": "> 0",
    }


class ISTarget(RecursiveTarget):
    """Importance-sampling transfer target (the paper's IST baseline)."""

    Config: ClassVar[type] = ISConfig
    name = "is"

    def __init__(self, cfg: Any = None) -> None:
        cfg = cfg if cfg is not None else ISConfig()
        self.weight_kind = str(cfg.dynamics_weight)  # checked with the rest of its RANGES
        super().__init__(cfg)

    def _estimate(self, p: PreparedWindows, gamma: float) -> torch.Tensor:
        clip = float(self.cfg.max_abs_value)
        return is_values(p.reward, p.rho_pi, p.w_d, p.bootstrap, gamma, p.done, clip=clip)


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[ValueTarget] = ISTarget
