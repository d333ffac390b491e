"""MAML's objectives as pure functions of the flat policy parameters (docs/design.md, "MAML").

A `Samples` holds K tasks' transitions as `[K, N, ...]` tensors with a weight per row
(0 on padding, 1 on the task's own steps, `transfer_coef` on transferred rows). Every
objective is a weighted mean over a task's rows, `[K]`.

- The inner objective is the likelihood-ratio ("LVC", ProMP) form
  J_in(θ) = Σ_n w_n · π_θ(a_n|s_n) / μ(a_n|s_n) · Â_n / Σ_n w_n, μ the stored behaviour
  probability. At θ = the sampling policy its value is mean Â and its gradient the policy
  gradient; its Hessian, (∇² log π + ∇ log π ∇ log πᵀ) Â in expectation, is the one whose
  second term credits the pre-update sampling distribution (the plain log π · Â form drops it).
- `adapt` takes `inner_steps` gradient-ascent steps θ_{i+1} = θ_i + α ∇J_in(θ_i; D_i), one
  per task at once (θ expanded to `[K, P]`), with the graph kept (`create_graph=True`) for
  exact second-order meta-gradients, or cut (`first_order`), which drops exactly the
  Hessian term: d θ'/d θ = I.
- The outer objectives: the plain ratio surrogate (TRPO's) and ProMP's clipped one (PPO).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from drat_cli.bases.maml.policy import PolicySpec, distribution, gaussian_kl, log_prob


@dataclass
class Samples:
    """K tasks' rows: observations, unclipped actions, behaviour log-probabilities,
    advantages and row weights, all `[K, N, ...]`."""

    obs: torch.Tensor
    action: torch.Tensor
    logp: torch.Tensor
    adv: torch.Tensor
    weight: torch.Tensor

    def __len__(self) -> int:
        return int(self.obs.shape[0])


def weighted_mean(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Σ w x / Σ w over the last dim (0 where a task has no weight)."""
    return (x * weight).sum(-1) / weight.sum(-1).clamp(min=1e-12)


def ratio(spec: PolicySpec, theta: torch.Tensor, s: Samples) -> torch.Tensor:
    """π_θ(a|s) / μ(a|s) `[K, N]`, formed in log space."""
    return torch.exp(log_prob(spec, theta, s.obs, s.action) - s.logp)


def inner_objective(spec: PolicySpec, theta: torch.Tensor, s: Samples) -> torch.Tensor:
    """J_in `[K]`: the LVC surrogate, weighted mean of ratio · Â."""
    return weighted_mean(ratio(spec, theta, s) * s.adv, s.weight)


def adapt(
    spec: PolicySpec,
    theta: torch.Tensor,
    batches: list[Samples],
    inner_lr: float,
    first_order: bool = False,
) -> list[torch.Tensor]:
    """θ_1 … θ_n `[K, P]`, one inner step per batch (batch i sampled with θ_i, θ_0 = θ).

    `theta` is `[P]` (shared, expanded to the K tasks) or `[K, P]`; gradients flow back to
    it through every step unless `first_order`, where each step's gradient is a constant."""
    with torch.enable_grad():
        k = len(batches[0])
        cur = theta.expand(k, -1) if theta.dim() == 1 else theta
        if not cur.requires_grad:
            cur = cur.detach().requires_grad_(True)
        out = []
        for batch in batches:
            j = inner_objective(spec, cur, batch).sum()  # tasks are independent rows of cur
            (grad,) = torch.autograd.grad(j, cur, create_graph=not first_order)
            cur = cur + inner_lr * (grad.detach() if first_order else grad)
            out.append(cur)
    return out


def surrogate(spec: PolicySpec, theta: torch.Tensor, s: Samples) -> torch.Tensor:
    """The plain ratio surrogate `[K]` (TRPO's outer objective)."""
    return weighted_mean(ratio(spec, theta, s) * s.adv, s.weight)


def clipped_surrogate(
    spec: PolicySpec, theta: torch.Tensor, s: Samples, clip_eps: float
) -> torch.Tensor:
    """ProMP's clipped objective `[K]`: mean of min(r Â, clip(r, 1 − ε, 1 + ε) Â)."""
    r = ratio(spec, theta, s)
    clipped = torch.clamp(r, 1.0 - clip_eps, 1.0 + clip_eps)
    return weighted_mean(torch.minimum(r * s.adv, clipped * s.adv), s.weight)


def mean_kl(spec: PolicySpec, old: torch.Tensor, new: torch.Tensor, s: Samples) -> torch.Tensor:
    """KL(π_old ‖ π_new) averaged over each task's rows `[K]` (old without gradient)."""
    mean_o, log_std_o = distribution(spec, old.detach(), s.obs)
    mean_n, log_std_n = distribution(spec, new, s.obs)
    return weighted_mean(gaussian_kl(mean_o, log_std_o, mean_n, log_std_n), s.weight)
