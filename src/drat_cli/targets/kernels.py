"""Dynamics-weight kernels for DRaE: what w_d means on a deterministic simulator.

All functions are pure, batched over any leading shape `[...]`, and work in the normalised
state-change space of the dynamics ensemble (`y` is the transition's normalised s' − s).
They return log-weights; `estimators.log_ratio_to_weight` clips them to [ρ_l, ρ_max].

Why kernels (docs/design.md, "The dynamics weight"): MuJoCo replays (s, a) exactly, so the
true ratio p_j(s'|s,a) / p_i(s'|s,a) is 0 whenever the tasks' dynamics differ, and the
literal Algorithm 1 line 10, `p_ψ^j(s'|s,a) / N(s'; s', σ)` with σ the smallest predicted
std, puts a transferred s' 10–15 predicted stds from task j's mean in every dimension: the
joint log ratio is about −600 and every weight sits at ρ_l. A kernel gives the reference
Gaussian a width that reflects how much the tasks differ at (s, a).

- `paper`:         log p_ψ^j(y) − log N(y; y, σ_min) (Alg. 1 line 10 read literally).
- `between-task`:  s_d² = σ_j,d² + τ_d², τ_d the spread over training tasks of the predicted
                   means at (s, a); log w = −½ Σ_d (y_d − μ_j,d)² / s_d² ∈ (−∞, 0], i.e.
                   N(y; μ_j, s) / N(y; y, s): the likelihood of y under task j measured in
                   units of how much the tasks differ there.
- `smoothed-ratio`: the ratio the DR estimator really wants, p_j / p_i (Eq. 5), after both
                   transition laws are smoothed by the same between-task kernel N(0, τ²):
                   log N(y; μ_j, σ_j² + τ²) − log N(y; μ_i, σ_i² + τ²). As τ → 0 it is
                   direct DR's ratio; with τ it stays finite on deterministic dynamics.
- `one`:           w_d ≡ 1 (ablation: DR with the policy ratio only).
- `classifier`:    DARC-style density ratio of two task classifiers (targets/classifier.py).

`between-task` with `bandwidth: model_rmse` uses s_d = p_ψ^j's held-out RMSE of its
predicted mean in dimension d (how far task j's real next states lie from its prediction)
instead of σ_j² + τ² (`model_rmse_log_weight`).

`per_dim` reports the geometric mean over the d dimensions (the joint log weight over d).
"""

from __future__ import annotations

import math

import torch

from drat_cli.targets.estimators import LOG_RATIO_MODES


def _reduce(per_dim_log_w: torch.Tensor, log_ratio: str) -> torch.Tensor:
    if log_ratio not in LOG_RATIO_MODES:
        raise ValueError(f"log_ratio must be one of {LOG_RATIO_MODES}, got {log_ratio!r}")
    total = per_dim_log_w.sum(-1)
    return total / per_dim_log_w.shape[-1] if log_ratio == "per_dim" else total


def between_task_spread(task_means: torch.Tensor) -> torch.Tensor:
    """τ `[..., d]`: population std over the task axis 0 of predicted means `[K, ..., d]`.

    K = 1 gives τ = 0 (one task cannot differ from itself).
    """
    return task_means.std(dim=0, unbiased=False)


def gaussian_log_density(y: torch.Tensor, mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """Per-dimension log N(y; mean, var) `[..., d]`."""
    return -0.5 * ((y - mean) ** 2 / var + torch.log(2.0 * math.pi * var))


def between_task_log_weight(
    y: torch.Tensor,
    mean_j: torch.Tensor,
    std_j: torch.Tensor,
    tau: torch.Tensor,
    log_ratio: str = "joint",
    min_var: float = 1e-12,
) -> torch.Tensor:
    """log N(y; μ_j, s) / N(y; y, s) with s² = σ_j² + τ²: −½ Σ_d (y_d − μ_j,d)² / s_d² ≤ 0.

    Equals 0 (w_d = 1) when y is task j's predicted mean and falls with the distance in units
    of s. `min_var` keeps a zero-variance dimension from dividing by zero.
    """
    var = (std_j**2 + tau**2).clamp(min=min_var)
    return _reduce(-0.5 * (y - mean_j) ** 2 / var, log_ratio)


def model_rmse_log_weight(
    y: torch.Tensor,
    mean_j: torch.Tensor,
    rmse_j: torch.Tensor,
    log_ratio: str = "joint",
    min_var: float = 1e-12,
) -> torch.Tensor:
    """−½ Σ_d (y_d − μ_j,d)² / e_d², e_d = p_ψ^j's held-out RMSE of the predicted mean in
    dimension d (`bandwidth: model_rmse`): the between-task kernel with the model's measured
    error as its width, rather than its predicted std."""
    var = (rmse_j**2).clamp(min=min_var)
    return _reduce(-0.5 * (y - mean_j) ** 2 / var, log_ratio)


def smoothed_ratio_log_weight(
    y: torch.Tensor,
    mean_j: torch.Tensor,
    std_j: torch.Tensor,
    mean_i: torch.Tensor,
    std_i: torch.Tensor,
    tau: torch.Tensor,
    log_ratio: str = "joint",
    min_var: float = 1e-12,
) -> torch.Tensor:
    """log N(y; μ_j, σ_j² + τ²) − log N(y; μ_i, σ_i² + τ²), per dimension then reduced."""
    tau2 = tau**2
    var_j = (std_j**2 + tau2).clamp(min=min_var)
    var_i = (std_i**2 + tau2).clamp(min=min_var)
    per_dim = gaussian_log_density(y, mean_j, var_j) - gaussian_log_density(y, mean_i, var_i)
    return _reduce(per_dim, log_ratio)


def paper_log_weight(
    y: torch.Tensor,
    mean_j: torch.Tensor,
    std_j: torch.Tensor,
    sigma: float,
    log_ratio: str = "joint",
) -> torch.Tensor:
    """log p_ψ^j(y) − log N(y; y, σ I): Algorithm 1 line 10 with one σ for every dimension."""
    peak = -0.5 * math.log(2.0 * math.pi * sigma * sigma)
    per_dim = gaussian_log_density(y, mean_j, std_j**2) - peak
    return _reduce(per_dim, log_ratio)


def masked_quantiles(
    x: torch.Tensor, valid: torch.Tensor, qs: tuple[float, ...] = (0.05, 0.25, 0.5, 0.75, 0.95)
) -> dict[float, float]:
    """Quantiles of `x` over the valid entries only (padding never counts); NaN when none."""
    vals = x[valid].to(torch.float64)
    if vals.numel() == 0:
        return {q: math.nan for q in qs}
    out = torch.quantile(vals, torch.tensor(qs, dtype=torch.float64, device=vals.device))
    return {q: float(v) for q, v in zip(qs, out, strict=True)}


def model_based_targets(
    reward: torch.Tensor,
    w_d: torch.Tensor,
    v_dr_next: torch.Tensor,
    v_target_next: torch.Tensor,
    v_target_model_next: torch.Tensor,
    gamma: float,
    done: torch.Tensor,
    model_done: torch.Tensor | None = None,
) -> torch.Tensor:
    """`drae-mb` critic target `r_j + γ[V̄(ŝ'_j) + w_d (V_DR(s') − V̄(s'))]` (ours, not the paper's).

    ŝ'_j is the ensemble's mean next state under task j. As w_d → 0 this is a one-step
    model-based target; with w_d = 1 it is `r_j + γ V_DR(s')` plus the model's correction
    V̄(ŝ'_j) − V̄(s'), which vanishes when the model predicts s' exactly. A terminal s' has
    value 0 (both V_DR(s') and V̄(s')); `model_done` marks a terminal ŝ'_j.
    """
    zero = torch.zeros_like(reward)
    dr = torch.where(done, zero, v_dr_next - v_target_next)
    mb_done = done if model_done is None else model_done
    mb = torch.where(mb_done, zero, v_target_model_next)
    return reward + gamma * (mb + w_d * dr)
