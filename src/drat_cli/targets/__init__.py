"""Value targets (td | is | dr | drae) and the pure estimator functions behind them."""

from drat_cli.targets.estimators import (
    dr_values,
    drae_weights,
    is_values,
    log_ratio_to_weight,
    next_values,
    off_policy_values,
    policy_ratio,
    rho_l_update,
    rho_var,
)

__all__ = [
    "dr_values",
    "drae_weights",
    "is_values",
    "log_ratio_to_weight",
    "next_values",
    "off_policy_values",
    "policy_ratio",
    "rho_l_update",
    "rho_var",
]
