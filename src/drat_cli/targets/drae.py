"""`dr` (direct DR, paper Sec. 3.2) and `drae` (DRaT's DRaE, Alg. 1) value targets.

Both run the per-decision DR recursion (paper Eq. 5, docs/design.md) over `[B, H]` windows,

    V_DR(s_t) = V(s_t) + ρπ(t) [r_j(t) + γ w_d(t) V_DR(s_{t+1}) − Q(s_t, a_t)],

and give the critic target `r_j(t) + γ w_d(t) V_DR(s_{t+1})` for every step. They differ
in the dynamics weight w_d computed once per transfer set by `dynamics_weights`:

- `dr`:   w_d = p_ψ^j(s'|s,a) / p_ψ^i(s'|s,a), unclipped (a finite guard `max_log_w_d` only).
- `drae`: w_d = clip(p_ψ^j(s'|s,a) / N(s'; s', σ), ρ_l, ρ_max), ρ_l from Eq. 10 (below).

Targets hold no state: ρ_l is the transfer component's (transfer/component.py). Each
`targets` call returns ρ_var (Eq. 10 with the critic standing in for V_j, and the window's
own V_DR(s_{t+1})) on its valid transitions; at the end of an iteration the transfer
component sets ρ_l to the mean of clip(ρ_var, 0, 1) over them (`rho_l_update`;
denominators below 1e-8 in magnitude left out; ρ_l unchanged when no transition was kept)
when `updates_rho_l`. Weights of a transfer set built after that use the new ρ_l, as in
Alg. 1 (line 10 uses the ρ_l that line 13 set in the previous iteration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from drat_cli.api import DynamicsModel, TargetOutput, TransferWindows
from drat_cli.targets.estimators import (
    LOG_RATIO_MODES,
    RHO_VAR_EPS,
    PreparedWindows,
    dr_values,
    drae_log_ratio,
    drae_weights,
    next_values,
    rho_l_update,
    rho_var,
)

WEIGHT_KINDS = ("drae", "direct", "none")

# what `targets` reports for every batch of windows (the transfer component averages them
# over an iteration and adds the weights' diagnostics; logged under `target/`)
DIAGNOSTICS = (
    "rho_pi_mean",
    "rho_pi_std",
    "rho_pi_frac_clipped",
    "w_d_mean",
    "w_d_std",
    "w_d_frac_at_rho_l",
    "rho_l",
    "rho_var_mean",
    "rho_var_frac_kept",
    "v_est_mean",
    "v_est_std",
    "v_mean",
    "target_mean",
    "target_std",
    "target_frac_at_bound",
    "rho_var_count",
)


@dataclass
class DRConfig:
    """Keys under `target:` for `dr`."""

    name: str = "dr"
    horizon: int = 20  # window length H of the recursion (full trajectories when H >= T)
    log_ratio: str = "joint"  # joint | per_dim (log ratio divided by the state dim)
    max_log_rho_pi: float = 3.0  # ρπ = exp(min(log π − log μ, this)) keeps ρπ ≤ e^3 ≈ 20
    max_log_w_d: float = 10.0  # numerical guard only: |log w_d| ≤ this (w_d ≤ 2.2e4)
    max_abs_value: float = 1e6  # numerical guard: estimates and targets clamped to ±this

    RANGES: ClassVar[dict[str, str]] = {
        "horizon": ">= 1",
        "log_ratio": "{joint, per_dim}",
        "max_log_rho_pi": ">= 0",
        "max_log_w_d": ">= 0",
        "max_abs_value": "> 0",
    }


@dataclass
class DRAEConfig:
    """Keys under `target:` for `drae`."""

    name: str = "drae"
    horizon: int = 20  # window length H of the recursion (full trajectories when H >= T)
    sigma: float | None = None  # reference std σ; None = the smallest std p_ψ^j predicts
    rho_max: float = 1.0  # upper clip of w_d
    log_ratio: str = "joint"  # joint | per_dim (geometric mean over state dims)
    max_log_rho_pi: float = 3.0  # ρπ = exp(min(log π − log μ, this)) keeps ρπ ≤ e^3 ≈ 20
    max_abs_value: float = 1e6  # numerical guard: estimates and targets clamped to ±this

    RANGES: ClassVar[dict[str, str]] = {
        "horizon": ">= 1",
        "sigma": "> 0",
        "rho_max": "> 0",
        "log_ratio": "{joint, per_dim}",
        "max_log_rho_pi": ">= 0",
        "max_abs_value": "> 0",
    }


class RecursiveTarget:
    """Shared machinery of `is`, `dr` and `drae`: weights and the recursion's targets.

    Subclasses set `Config`, `weight_kind` (drae | direct | none) and `_estimate`.
    """

    Config: ClassVar[type]
    weight_kind: str = "drae"
    needs_critic: bool = True
    metrics: tuple[str, ...] = DIAGNOSTICS
    plots: ClassVar[dict[str, str]] = {
        "rho_pi_mean": "mean ρπ of transferred transitions",
        "w_d_mean": "mean dynamics weight w_d",
        "rho_l": "ρ_l (DRaE's lower clip)",
        "v_est_std": "std of the estimates V̂ (Fig. 1)",
    }

    def __init__(self, cfg: Any = None) -> None:
        self.cfg = cfg if cfg is not None else self.Config()
        self.name: str = str(self.cfg.name)
        mode = str(self.cfg.log_ratio)
        if mode not in LOG_RATIO_MODES:
            raise ValueError(f"target {self.name}: log_ratio must be one of {LOG_RATIO_MODES}")
        if self.weight_kind not in WEIGHT_KINDS:
            raise ValueError(f"target {self.name}: dynamics weight must be one of {WEIGHT_KINDS}")
        self.horizon: int = int(self.cfg.horizon)
        self.needs_dynamics: bool = self.weight_kind != "none"
        self.updates_rho_l: bool = self.weight_kind == "drae"

    # ------------------------------------------------------------ weights
    @torch.no_grad()
    def dynamics_weights(
        self,
        source_task: torch.Tensor,
        target_task: torch.Tensor,
        obs: torch.Tensor,
        act: torch.Tensor,
        next_obs: torch.Tensor,
        dynamics: DynamicsModel | None = None,
        rho_l: float = 0.0,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """w_d `[M, T]` of transitions `obs/act/next_obs[M, T, ·]` moved from source to target,
        and diagnostics of the weights.

        Called once per iteration when the transfer set is built; the transfer component
        stores the result in `TransferWindows.w_d`. Padded steps get finite (ignored)
        weights. `rho_l` is DRaE's lower clip (Alg. 1 line 10).
        """
        shape = tuple(torch.as_tensor(obs).shape[:2])
        if self.weight_kind == "none":
            return torch.ones(shape, dtype=torch.float32), {}
        if dynamics is None:
            raise ValueError(f"target {self.name} needs a dynamics model for its weights")
        mode = str(self.cfg.log_ratio)
        lp_j = dynamics.log_prob(target_task, obs, act, next_obs)
        d = int(dynamics.obs_dim)
        if self.weight_kind == "direct":
            lp_i = dynamics.log_prob(source_task, obs, act, next_obs)
            log_w = lp_j - lp_i
            log_w = log_w / d if mode == "per_dim" else log_w
            bound = float(self.cfg.max_log_w_d)
            w = torch.exp(torch.nan_to_num(log_w, nan=-math.inf).clamp(-bound, bound))
            return w, {"w_d_frac_guarded": float((log_w.abs() > bound).float().mean())}
        sigma = self.cfg.sigma
        if sigma is None:
            sigma = dynamics.min_std(target_task, obs, act)
        rho_max = float(self.cfg.rho_max)
        w = drae_weights(lp_j, float(sigma), d, rho_l, rho_max, mode)
        log_w = drae_log_ratio(lp_j, float(sigma), d, mode)
        log_lo = math.log(rho_l) if rho_l > 0 else -math.inf
        return w, {
            "sigma": float(sigma),
            "w_d_frac_clipped_low": float((~(log_w > log_lo)).float().mean()),
            "w_d_frac_clipped_high": float((log_w > math.log(rho_max)).float().mean()),
            "log_ratio_mean": float(torch.nan_to_num(log_w).clamp(-1e6, 1e6).mean()),
        }

    # ------------------------------------------------------------ targets
    def _estimate(self, p: PreparedWindows, gamma: float) -> torch.Tensor:
        clip = float(self.cfg.max_abs_value)
        return dr_values(p.reward, p.v, p.q, p.rho_pi, p.w_d, p.bootstrap, gamma, p.done, clip=clip)

    @torch.no_grad()
    def values(self, windows: TransferWindows, gamma: float) -> torch.Tensor:
        """The estimates V̂(s_t) themselves (V_DR, or V_IS for `is`) `[B, H]`, 0 where padded.

        For diagnostics such as the value error against Monte-Carlo returns.
        """
        p = PreparedWindows(windows, float(self.cfg.max_log_rho_pi))
        return torch.where(p.valid, self._estimate(p, gamma), 0.0)

    @torch.no_grad()
    def targets(self, windows: TransferWindows, gamma: float, rho_l: float = 0.0) -> TargetOutput:
        """Critic targets `r(t) + γ w_d(t) V̂(s_{t+1})` `[B, H]` (0 where padded), diagnostics,
        and ρ_var with the mask of the transitions that count towards ρ_l."""
        p = PreparedWindows(windows, float(self.cfg.max_log_rho_pi))
        est = self._estimate(p, gamma)
        nxt = next_values(est, p.bootstrap, p.done)
        bound = float(self.cfg.max_abs_value)
        y = torch.where(p.valid, (p.reward + gamma * p.w_d * nxt).clamp(-bound, bound), 0.0)
        rv, keep = rho_var(p.rho_pi, p.v, p.v_next, nxt, gamma, RHO_VAR_EPS)
        keep = keep & p.valid
        rv_mean = rho_l_update([rv], [keep])
        rho_mean, rho_std = p.masked_stats(p.rho_pi)
        w_mean, w_std = p.masked_stats(p.w_d)
        est_mean, est_std = p.masked_stats(est)
        y_mean, y_std = p.masked_stats(y)
        if self.weight_kind == "drae":
            at_low = p.w_d <= rho_l * (1.0 + 1e-6)
        else:
            at_low = torch.zeros_like(p.valid)
        diag = {
            "rho_pi_mean": rho_mean,
            "rho_pi_std": rho_std,
            "rho_pi_frac_clipped": p.frac(p.rho_pi_clipped),
            "w_d_mean": w_mean,
            "w_d_std": w_std,
            "w_d_frac_at_rho_l": p.frac(at_low),
            "rho_l": rho_l,
            "rho_var_mean": rv_mean if rv_mean is not None else 0.0,
            "rho_var_frac_kept": p.frac(keep),
            "v_est_mean": est_mean,
            "v_est_std": est_std,
            "v_mean": p.masked_stats(p.v)[0],
            "target_mean": y_mean,
            "target_std": y_std,
            "target_frac_at_bound": p.frac((y.abs() >= bound) | (est.abs() >= bound)),
        }
        return TargetOutput(y, diag, rv, keep)

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state


class DRTarget(RecursiveTarget):
    """Direct DR (Sec. 3.2): unbiased with the true ratios, high variance with large ones."""

    Config: ClassVar[type] = DRConfig
    name = "dr"
    weight_kind = "direct"


class DRAETarget(RecursiveTarget):
    """DRaE (Alg. 1): DR with w_d = clip(p^j / N(σ), ρ_l, ρ_max) and ρ_l from Eq. 10."""

    Config: ClassVar[type] = DRAEConfig
    name = "drae"
    weight_kind = "drae"
