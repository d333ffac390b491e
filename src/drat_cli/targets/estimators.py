"""Pure tensor functions behind the value targets: DR / IS recursions and the DRaE weights.

Everything here is batched over a leading dimension B, works in float32 and float64, and
uses no autograd state (callers run it under `torch.no_grad()`). Ratios are formed in log
space and clamped before `exp`, so extreme log-densities give finite weights.

Conventions (docs/design.md, "Notation"): `rho_pi[b, t] = π(a_t|s_t, z_j) / μ(a_t|s_t)`,
`w_d[b, t]` the dynamics weight of (s_t, a_t, s_{t+1}), `bootstrap[b] = V̄(s_{t+H})`,
`dones[b, t]` True when s_{t+1} is terminal (its value is then 0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch

RHO_VAR_EPS = 1e-8  # |denominator| below this leaves a transition out of the ρ_l mean
LOG_RATIO_MODES = ("joint", "per_dim")
# numerical guard of an unclipped weight (`rho_max: null`): exp(60) ≈ 1e26 stays finite in
# float32 even after a product with values up to `max_abs_value`
MAX_LOG_WEIGHT = 60.0
ROW_WEIGHT_MAX = 5.0  # `weighting: loss`: the upper clip of w_d / mean_slot(w_d)


def _next_value(nxt: torch.Tensor, dones: torch.Tensor | None, t: int) -> torch.Tensor:
    if dones is None:
        return nxt
    return torch.where(dones[:, t], torch.zeros_like(nxt), nxt)


def off_policy_values(
    rewards: torch.Tensor,
    rho_pi: torch.Tensor,
    w_d: torch.Tensor,
    bootstrap: torch.Tensor,
    gamma: float,
    dones: torch.Tensor | None = None,
    values: torch.Tensor | None = None,
    q_values: torch.Tensor | None = None,
    *,
    clip: float | None = None,
) -> torch.Tensor:
    """The one per-decision off-policy recursion behind DR and IS (paper Eq. 5), `[B, H]`.

    `out[:, t] = V(s_t) + ρπ(t) (r(t) + γ w_d(t) out[:, t+1] − Q(s_t, a_t))`, recursing
    backwards from `bootstrap` (the value of s_{t+H}) and cutting at terminal steps. Without
    `values` and `q_values` the control variate is V = Q = 0, which is per-decision
    importance sampling; the terms are then skipped rather than added as zeros. A loop over
    H, batched over B. `clip` (optional) clamps every step's estimate to [−clip, clip]
    before it feeds the previous step: products of large weights over long windows overflow
    float32 otherwise.
    """
    if (values is None) != (q_values is None):
        raise ValueError("give both values and q_values (DR) or neither (IS)")
    horizon = rewards.shape[1]
    out = torch.empty_like(rewards)
    nxt = bootstrap
    for t in range(horizon - 1, -1, -1):
        nxt_t = _next_value(nxt, dones, t)
        if values is None or q_values is None:
            step = rho_pi[:, t] * (rewards[:, t] + gamma * w_d[:, t] * nxt_t)
        else:
            step = values[:, t] + rho_pi[:, t] * (
                rewards[:, t] + gamma * w_d[:, t] * nxt_t - q_values[:, t]
            )
        out[:, t] = step if clip is None else step.clamp(-clip, clip)
        nxt = out[:, t]
    return out


def dr_values(
    rewards: torch.Tensor,
    values: torch.Tensor,
    q_values: torch.Tensor,
    rho_pi: torch.Tensor,
    w_d: torch.Tensor,
    bootstrap: torch.Tensor,
    gamma: float,
    dones: torch.Tensor | None = None,
    *,
    clip: float | None = None,
) -> torch.Tensor:
    """Per-decision DR estimates V_DR(s_t) (Eq. 5): `off_policy_values` with V and Q."""
    return off_policy_values(
        rewards, rho_pi, w_d, bootstrap, gamma, dones, values, q_values, clip=clip
    )


def is_values(
    rewards: torch.Tensor,
    rho_pi: torch.Tensor,
    w_d: torch.Tensor,
    bootstrap: torch.Tensor,
    gamma: float,
    dones: torch.Tensor | None = None,
    *,
    clip: float | None = None,
) -> torch.Tensor:
    """Per-decision IS estimates `ρπ(t) (r(t) + γ w_d(t) V_IS(s_{t+1}))`: `off_policy_values`
    with V = Q = 0 (no control variate)."""
    return off_policy_values(rewards, rho_pi, w_d, bootstrap, gamma, dones, clip=clip)


def dr2_values(
    reward_model: torch.Tensor,
    values: torch.Tensor,
    q_values: torch.Tensor,
    trace: torch.Tensor,
    w_d: torch.Tensor,
    v_target_next: torch.Tensor,
    v_target_model_next: torch.Tensor,
    bootstrap: torch.Tensor,
    gamma: float,
    dones: torch.Tensor | None = None,
    *,
    clip: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """`dr2`'s recursion (docs/design.md): the estimates V_DR2(s_t) and the critic targets,
    both `[B, H]`, doubly robust in the policy and the dynamics:

        y(t)       = r̂_j(t) + γ ( V̄(ŝ'_j) + w_d(t) (V_DR2(s_{t+1}) − V̄(s_{t+1})) )
        V_DR2(s_t) = V(s_t) + c_t (y(t) − Q(s_t, a_t)),

    backwards from `bootstrap` (V_DR2(s_{t+H}) = V̄(s_{t+H})). `reward_model` is r̂_j, task
    j's reward at the model's next state ŝ'_j, `v_target_model_next` V̄(ŝ'_j), `trace` c_t
    (ρπ or min(1, ρπ)). At a terminal step (`dones`) everything after s_{t+1} is 0: the
    model's next state counts as terminal too, so y(t) = r̂_j(t). `clip` clamps each
    estimate to [−clip, clip] before it feeds the previous step (targets likewise).
    With an exact critic (V = V_j^π, Q = Q_j^π, V̄ = V) and an exact model (ŝ'_j task j's
    next state, so Q = r̂_j + γ V̄(ŝ'_j)) every bracket is 0 whatever w_d and c_t.
    """
    horizon = reward_model.shape[1]
    est = torch.empty_like(reward_model)
    y = torch.empty_like(reward_model)
    nxt = bootstrap.to(reward_model.dtype)
    for t in range(horizon - 1, -1, -1):
        correction = w_d[:, t] * (nxt - v_target_next[:, t])
        y_t = reward_model[:, t] + gamma * (v_target_model_next[:, t] + correction)
        if dones is not None:
            y_t = torch.where(dones[:, t], reward_model[:, t], y_t)
        step = values[:, t] + trace[:, t] * (y_t - q_values[:, t])
        if clip is not None:
            y_t, step = y_t.clamp(-clip, clip), step.clamp(-clip, clip)
        y[:, t], est[:, t] = y_t, step
        nxt = step
    return est, y


def slot_row_weights(
    w_d: torch.Tensor, slot: torch.Tensor, max_weight: float = ROW_WEIGHT_MAX
) -> torch.Tensor:
    """`weighting: loss` (self-normalised weighted DR): each transferred row's loss weight
    `clip(w_d / mean_slot(w_d), 0, max_weight)` `[K]`, for rows `w_d[K]` of the meta-batch
    slots `slot[K]`; the mean is over the rows of the row's own slot. A slot whose weights
    are all 0 gives its rows 0 (no row of it is plausible)."""
    slot = slot.long()
    n = int(slot.max()) + 1 if slot.numel() else 0
    w = w_d.to(torch.float64)
    total = torch.zeros(n, dtype=w.dtype, device=w.device).index_add_(0, slot, w)
    count = torch.zeros(n, dtype=w.dtype, device=w.device).index_add_(0, slot, torch.ones_like(w))
    mean = (total / count.clamp(min=1.0))[slot]
    out = torch.where(mean > 0, w / torch.where(mean > 0, mean, 1.0), 0.0)
    return out.clamp(0.0, max_weight).to(w_d.dtype)


def next_values(
    estimates: torch.Tensor, bootstrap: torch.Tensor, dones: torch.Tensor | None = None
) -> torch.Tensor:
    """The estimate of s_{t+1} each step sees: `estimates[:, t+1]`, `bootstrap` last, 0 if done.

    The critic target of step t is `r(t) + γ w_d(t) next_values(...)[:, t]`.
    """
    nxt = torch.cat([estimates[:, 1:], bootstrap[:, None].to(estimates.dtype)], dim=1)
    if dones is not None:
        nxt = torch.where(dones, torch.zeros_like(nxt), nxt)
    return nxt


def policy_ratio(
    log_pi: torch.Tensor, behaviour_logp: torch.Tensor, max_log_rho: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """ρπ = exp(min(log π − log μ, max_log_rho)) and the mask of ratios the clamp cut.

    A NaN log-ratio (e.g. −inf − −inf) is treated as −inf, i.e. ρπ = 0, so it cannot reach
    a loss; +inf is cut to the clamp.
    """
    log_rho = torch.nan_to_num(log_pi - behaviour_logp, nan=-math.inf)
    clipped = log_rho > max_log_rho
    return torch.exp(log_rho.clamp(max=max_log_rho)), clipped


def log_ratio_to_weight(log_ratio: torch.Tensor, lo: float, hi: float | None) -> torch.Tensor:
    """`clip(exp(log_ratio), lo, hi)` computed as `exp(clip(log_ratio, log lo, log hi))`.

    Never NaN or inf: NaN counts as −inf (weight `lo`), ±inf are clamped like any value.
    `lo = 0` is allowed (the lower clamp is then −inf and exp gives exactly 0). `hi = None`
    (or inf) is no upper clip (`target.rho_max: null`, Algorithm 1): only the numerical
    guard log w ≤ MAX_LOG_WEIGHT keeps the weight finite in float32.
    """
    hi_f = math.inf if hi is None else float(hi)
    if not (0.0 <= lo <= hi_f) or math.isnan(hi_f):
        raise ValueError(f"need 0 <= lo <= hi, got lo={lo}, hi={hi}")
    log_lo = math.log(lo) if lo > 0 else -math.inf
    log_hi = min(math.log(hi_f), MAX_LOG_WEIGHT) if hi_f > 0 else -math.inf
    hi = hi_f if math.isfinite(hi_f) else math.exp(MAX_LOG_WEIGHT)
    x = torch.nan_to_num(log_ratio, nan=-math.inf)
    return torch.exp(x.clamp(min=log_lo, max=log_hi)).clamp(min=lo, max=hi)


def gaussian_peak_log_density(sigma: float | torch.Tensor, state_dim: int) -> torch.Tensor:
    """log N(s'; s', σ I) = −(d/2) log(2πσ²): the isotropic Gaussian at its own mean."""
    sigma_t = torch.as_tensor(sigma, dtype=torch.float64)
    return -0.5 * state_dim * torch.log(2.0 * math.pi * sigma_t * sigma_t)


def drae_log_ratio(
    log_p_target: torch.Tensor,
    sigma: float | torch.Tensor,
    state_dim: int,
    log_ratio: str = "joint",
) -> torch.Tensor:
    """log(p^j(s'|s,a) / N(s'; s', σ)), joint or per state dimension (the joint one over d).

    `per_dim` is the geometric mean of the per-dimension ratios, which equals the joint
    ratio to the power 1/d when p^j is a diagonal Gaussian (our variant, docs/design.md).
    """
    if log_ratio not in LOG_RATIO_MODES:
        raise ValueError(f"log_ratio must be one of {LOG_RATIO_MODES}, got {log_ratio!r}")
    peak = gaussian_peak_log_density(sigma, state_dim)
    joint = log_p_target - peak.to(device=log_p_target.device, dtype=log_p_target.dtype)
    return joint / state_dim if log_ratio == "per_dim" else joint


def drae_weights(
    log_p_target: torch.Tensor,
    sigma: float | torch.Tensor,
    state_dim: int,
    rho_l: float,
    rho_max: float | None = 1.0,
    log_ratio: str = "joint",
) -> torch.Tensor:
    """DRaE dynamics weight `clip(p^j(s'|s,a) / N(s'; s', σ), ρ_l, ρ_max)` (Alg. 1 line 10).

    `log_p_target` is log p_ψ^j(s'|s,a) summed over the d state dims, in the normalised
    space the dynamics model uses; with σ at most the model's smallest std the ratio lies in
    [0, 1], so ρ_max = 1 only guards against a σ chosen too large.
    """
    return log_ratio_to_weight(
        drae_log_ratio(log_p_target, sigma, state_dim, log_ratio), rho_l, rho_max
    )


def rho_var(
    rho_pi: torch.Tensor,
    v_t: torch.Tensor,
    v_next: torch.Tensor,
    v_dr_next: torch.Tensor,
    gamma: float,
    eps: float = RHO_VAR_EPS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 10 with the critic standing in for V_j: `(ρπ γ V(s') − V(s)) / (γ ρπ V_DR(s'))`.

    Returns `(values, keep)`. `keep` marks transitions whose denominator magnitude is at
    least `eps` and whose value is finite; excluded entries hold 0 (not NaN), so the values
    can be logged or summed without masking first. Use `rho_l_update` for the mean.
    """
    denom = gamma * rho_pi * v_dr_next
    keep = denom.abs() >= eps
    safe = torch.where(keep, denom, torch.ones_like(denom))
    values = (rho_pi * gamma * v_next - v_t) / safe
    keep = keep & torch.isfinite(values)
    return torch.where(keep, values, torch.zeros_like(values)), keep


def rho_l_update(
    rho_var_values: Sequence[torch.Tensor], masks: Sequence[torch.Tensor], clip: bool = True
) -> float | None:
    """ρ_l = mean of clip(ρ_var, 0, 1) over the kept transitions of all the batches given
    (Alg. 1 line 13); None when none is kept (ρ_l then stays where it was). `clip=False`
    gives the plain mean of ρ_var (Eq. 10 as the paper states it).

    Each batch's clipped sum is formed on its own and the sums are added in order, so an
    iteration's ρ_l does not depend on how its windows were batched beyond float rounding.
    """
    total, count = 0.0, 0
    for values, mask in zip(rho_var_values, masks, strict=True):
        total += float((values.clamp(0.0, 1.0) if clip else values)[mask].sum())
        count += int(mask.sum())
    return total / count if count else None


class PreparedWindows:
    """TransferWindows tensors with padded steps neutralised, ready for the recursions.

    Padded (invalid) steps get ρπ = 1, w_d = 0, V = Q = 0 and reward = `carry` (V̄ of the
    state after the last valid step, 0 if that step is terminal). Both recursions then give
    exactly `carry` on padding, so the last valid step bootstraps from V̄(s_{t+1}) just as a
    full window does from `bootstrap = V̄(s_{t+H})`; garbage (NaN, inf) in padded entries
    never enters. Valid steps are assumed to form a prefix of each window (windows lie inside
    one trajectory, padded after its end). Critic targets on padding must be masked (set 0).
    """

    def __init__(self, windows: Any, max_log_rho_pi: float) -> None:
        reward = torch.as_tensor(windows.reward)
        dtype, device = reward.dtype if reward.is_floating_point() else torch.float32, reward.device

        def f(x: Any) -> torch.Tensor:
            return torch.as_tensor(x).to(device=device, dtype=dtype)

        valid = torch.as_tensor(windows.valid).to(device=device, dtype=torch.bool)
        done = torch.as_tensor(windows.done).to(device=device, dtype=torch.bool) & valid
        zero = torch.zeros_like(valid, dtype=dtype)
        vtn = torch.where(valid, f(windows.v_target_next), zero)
        last = valid.sum(dim=1) - 1
        has_valid = last >= 0
        rows = torch.arange(valid.shape[0], device=device)
        last_c = last.clamp(min=0)
        carry = torch.where(
            has_valid & ~done[rows, last_c], vtn[rows, last_c], torch.zeros_like(vtn[:, 0])
        )
        rho_pi, clipped = policy_ratio(f(windows.log_pi), f(windows.behaviour_logp), max_log_rho_pi)
        self.valid, self.done = valid, done
        self.reward = torch.where(valid, f(windows.reward), carry[:, None].expand_as(zero))
        self.q = torch.where(valid, f(windows.q), zero)
        self.v = torch.where(valid, f(windows.v), zero)
        self.v_next = torch.where(valid & ~done, f(windows.v_next), zero)
        self.v_target_next = vtn
        self.rho_pi = torch.where(valid, rho_pi, torch.ones_like(zero))
        self.rho_pi_clipped = clipped & valid
        self.w_d = torch.where(valid, f(windows.w_d), zero)
        self.bootstrap = carry

    def masked_stats(self, x: torch.Tensor) -> tuple[float, float]:
        """Mean and (population) std of `x` over the valid steps (0, 0 when none)."""
        vals = x[self.valid]
        if vals.numel() == 0:
            return 0.0, 0.0
        return float(vals.mean()), float(vals.std(unbiased=False))

    def frac(self, mask: torch.Tensor) -> float:
        """Fraction of valid steps where `mask` holds."""
        n = int(self.valid.sum())
        return float((mask & self.valid).sum()) / n if n else 0.0
