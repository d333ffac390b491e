"""`dr` (direct DR, paper Sec. 3.2) and `drae` (DRaT's DRaE, Alg. 1) value targets.

Both run the per-decision DR recursion of SPEC §5 over `[B, H]` windows,

    V_DR(s_t) = V(s_t) + ρπ(t) [r_j(t) + γ w_d(t) V_DR(s_{t+1}) − Q(s_t, a_t)],

and give the critic target `r_j(t) + γ w_d(t) V_DR(s_{t+1})` for every step. They differ
in the dynamics weight w_d computed once per transfer set by `dynamics_weights`:

- `dr`:   w_d = p_ψ^j(s'|s,a) / p_ψ^i(s'|s,a), unclipped (a finite guard `max_log_w_d` only).
- `drae`: w_d = clip(p_ψ^j(s'|s,a) / N(s'; s', σ), ρ_l, ρ_max), ρ_l from Eq. 10 (below).

ρ_l starts at 0; each `targets` call accumulates ρ_var (Eq. 10 with the critic standing in
for V_j, and the window's own V_DR(s_{t+1})) over its valid transitions, and
`end_iteration` sets ρ_l to the mean of clip(ρ_var, 0, 1) over them (denominators below
1e-8 in magnitude left out; ρ_l unchanged when no transition was kept). Weights of a
transfer set built after `end_iteration` use the new ρ_l, as in Alg. 1 (line 10 uses the
ρ_l that line 13 set in the previous iteration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from drat_cli.targets.estimators import (
    LOG_RATIO_MODES,
    RHO_VAR_EPS,
    PreparedWindows,
    dr_values,
    drae_log_ratio,
    log_ratio_to_weight,
    next_values,
    rho_var,
)

WEIGHT_KINDS = ("drae", "direct", "none")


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
    """Shared machinery of `is`, `dr` and `drae`: weights, windows, ρ_l bookkeeping.

    Subclasses set `Config`, `weight_kind` (drae | direct | none) and `_estimate`.
    """

    Config: ClassVar[type]
    weight_kind: str = "drae"
    needs_dynamics: bool = True  # instance value follows weight_kind

    def __init__(self, cfg: Any = None) -> None:
        self.cfg = cfg if cfg is not None else self.Config()
        self.name: str = str(self.cfg.name)
        mode = str(getattr(self.cfg, "log_ratio", "joint"))
        if mode not in LOG_RATIO_MODES:
            raise ValueError(f"target {self.name}: log_ratio must be one of {LOG_RATIO_MODES}")
        if self.weight_kind not in WEIGHT_KINDS:
            raise ValueError(f"target {self.name}: dynamics weight must be one of {WEIGHT_KINDS}")
        self.needs_dynamics: bool = self.weight_kind != "none"
        self.rho_l = 0.0
        self._acc_sum = 0.0
        self._acc_count = 0
        self._weight_diag: dict[str, float] = {}

    # ------------------------------------------------------------ weights
    @torch.no_grad()
    def dynamics_weights(
        self,
        source_task: Any,
        target_task: Any,
        obs: Any,
        act: Any,
        next_obs: Any,
        dynamics: Any = None,
    ) -> torch.Tensor:
        """w_d `[M, T]` of transitions `obs/act/next_obs[M, T, ·]` moved from source to target.

        Called once per iteration when the transfer set is built; the base stores the
        result in `TransferWindows.w_d`. Padded steps get finite (ignored) weights.
        """
        shape = tuple(torch.as_tensor(obs).shape[:2])
        if self.weight_kind == "none":
            return torch.ones(shape, dtype=torch.float32)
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
            self._weight_diag = {"w_d_frac_guarded": float((log_w.abs() > bound).float().mean())}
            return w
        sigma = self.cfg.sigma
        if sigma is None:
            sigma = dynamics.min_std(target_task, obs, act)
        log_w = drae_log_ratio(lp_j, float(sigma), d, mode)
        rho_max = float(self.cfg.rho_max)
        w = log_ratio_to_weight(log_w, self.rho_l, rho_max)
        log_lo = math.log(self.rho_l) if self.rho_l > 0 else -math.inf
        self._weight_diag = {
            "sigma": float(sigma),
            "w_d_frac_clipped_low": float((~(log_w > log_lo)).float().mean()),
            "w_d_frac_clipped_high": float((log_w > math.log(rho_max)).float().mean()),
            "log_ratio_mean": float(torch.nan_to_num(log_w).clamp(-1e6, 1e6).mean()),
        }
        return w

    # ------------------------------------------------------------ targets
    def _estimate(self, p: PreparedWindows, gamma: float) -> torch.Tensor:
        clip = float(self.cfg.max_abs_value)
        return dr_values(p.reward, p.v, p.q, p.rho_pi, p.w_d, p.bootstrap, gamma, p.done, clip=clip)

    @torch.no_grad()
    def values(self, windows: Any, gamma: float) -> torch.Tensor:
        """The estimates V̂(s_t) themselves (V_DR, or V_IS for `is`) `[B, H]`, 0 where padded.

        Pure: no ρ_var is accumulated (for diagnostics such as the value error vs returns).
        """
        p = PreparedWindows(windows, float(self.cfg.max_log_rho_pi))
        return torch.where(p.valid, self._estimate(p, gamma), 0.0)

    @torch.no_grad()
    def targets(self, windows: Any, gamma: float) -> tuple[torch.Tensor, dict[str, float]]:
        """Critic targets `r(t) + γ w_d(t) V̂(s_{t+1})` `[B, H]` (0 where padded), diagnostics."""
        p = PreparedWindows(windows, float(self.cfg.max_log_rho_pi))
        est = self._estimate(p, gamma)
        nxt = next_values(est, p.bootstrap, p.done)
        bound = float(self.cfg.max_abs_value)
        y = torch.where(p.valid, (p.reward + gamma * p.w_d * nxt).clamp(-bound, bound), 0.0)
        rv, keep = rho_var(p.rho_pi, p.v, p.v_next, nxt, gamma, RHO_VAR_EPS)
        keep = keep & p.valid
        n_keep = int(keep.sum())
        rv_sum = float(rv.clamp(0.0, 1.0)[keep].sum())
        self._acc_sum += rv_sum
        self._acc_count += n_keep
        rho_mean, rho_std = p.masked_stats(p.rho_pi)
        w_mean, w_std = p.masked_stats(p.w_d)
        est_mean, est_std = p.masked_stats(est)
        y_mean, y_std = p.masked_stats(y)
        if self.weight_kind == "drae":
            at_low = p.w_d <= self.rho_l * (1.0 + 1e-6)
        else:
            at_low = torch.zeros_like(p.valid)
        diag = {
            "rho_pi_mean": rho_mean,
            "rho_pi_std": rho_std,
            "rho_pi_frac_clipped": p.frac(p.rho_pi_clipped),
            "w_d_mean": w_mean,
            "w_d_std": w_std,
            "w_d_frac_at_rho_l": p.frac(at_low),
            "rho_l": self.rho_l,
            "rho_var_mean": rv_sum / n_keep if n_keep else 0.0,
            "rho_var_frac_kept": p.frac(keep),
            "v_est_mean": est_mean,
            "v_est_std": est_std,
            "v_mean": p.masked_stats(p.v)[0],
            "target_mean": y_mean,
            "target_std": y_std,
            "target_frac_at_bound": p.frac((y.abs() >= bound) | (est.abs() >= bound)),
            **self._weight_diag,
        }
        return y, diag

    def end_iteration(self) -> dict[str, float]:
        """Close the iteration: `drae` sets ρ_l = mean clip(ρ_var, 0, 1); all report it."""
        out = {"rho_var_count": float(self._acc_count), "rho_l": self.rho_l}
        if self._acc_count:  # no transferred transition this iteration: nothing to report
            mean = self._acc_sum / self._acc_count
            out["rho_var_mean"] = mean
            if self.weight_kind == "drae":
                self.rho_l = out["rho_l"] = mean
        self._acc_sum, self._acc_count = 0.0, 0
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"rho_l": self.rho_l, "acc_sum": self._acc_sum, "acc_count": self._acc_count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rho_l = float(state["rho_l"])
        self._acc_sum = float(state.get("acc_sum", 0.0))
        self._acc_count = int(state.get("acc_count", 0))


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
