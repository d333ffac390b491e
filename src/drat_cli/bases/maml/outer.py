"""MAML's outer optimisers: `ppo` (ProMP's, the default) and `trpo` (the MAML paper's).

Both re-adapt from the stored pre-update batches at every evaluation of the objective, so
the meta-gradient runs through the inner step(s) (losses.adapt).

- `PPOOuter`: `epochs` Adam steps on −mean_k J_clip,k(θ'_k(θ)) + Σ_i η_i KL_i, KL_i the mean
  KL between the policy that sampled inner batch i and the current one at stage i (ProMP's
  inner-KL penalty); with `adaptive_kl`, η_i halves when KL_i < target / 1.5 and doubles
  when KL_i > 1.5 · target after each outer step.
- `TRPOOuter`: the natural-gradient step of TRPO on the meta-objective: g = ∇ surrogate,
  conjugate gradient on the Hessian-vector product of the mean post-update KL (exact, by
  double backward through the inner step), the step scaled to KL = max_kl, then a
  backtracking line search accepting the first step that improves the surrogate with
  KL ≤ max_kl (none: θ stays).
Everything runs where θ lives (`run.device`), the samples with it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from drat_cli.bases.maml.losses import Samples, adapt, clipped_surrogate, mean_kl, surrogate
from drat_cli.bases.maml.policy import PolicySpec


class PPOOuter:
    def __init__(
        self,
        spec: PolicySpec,
        theta: torch.nn.Parameter,
        *,
        lr: float,
        epochs: int,
        clip_eps: float,
        inner_lr: float,
        inner_steps: int,
        first_order: bool,
        target_inner_kl: float,
        init_kl_penalty: float,
        adaptive_kl: bool,
    ) -> None:
        self.spec, self.theta = spec, theta
        self.optim = torch.optim.Adam([theta], lr=lr)
        self.epochs, self.clip_eps = int(epochs), float(clip_eps)
        self.inner_lr, self.first_order = float(inner_lr), bool(first_order)
        self.target_kl, self.adaptive = float(target_inner_kl), bool(adaptive_kl)
        self.kl_coef = torch.full(
            (int(inner_steps),), float(init_kl_penalty), dtype=torch.float64, device=theta.device
        )

    def step(
        self, pre: list[Samples], post: Samples, sampled_with: list[torch.Tensor]
    ) -> dict[str, float]:
        """One outer update; `sampled_with[i]` the parameters that sampled `pre[i]`."""
        spec = self.spec
        out: dict[str, float] = {}
        for epoch in range(self.epochs):
            stages = adapt(spec, self.theta, pre, self.inner_lr, self.first_order)
            objective = clipped_surrogate(spec, stages[-1], post, self.clip_eps).mean()
            before = [self.theta, *stages[:-1]]
            kls = torch.stack(
                [mean_kl(spec, sampled_with[i], before[i], pre[i]).mean() for i in range(len(pre))]
            )
            loss = -objective + (self.kl_coef.to(kls.dtype) * kls).sum()
            self.optim.zero_grad(set_to_none=True)
            loss.backward()
            self.optim.step()
            if epoch == 0:
                out["loss/outer_first"] = float(-objective.detach())
            out["loss/outer"] = float(-objective.detach())
            out["maml/inner_kl"] = float(kls.detach().mean())
        if self.adaptive:
            kls_d = kls.detach().to(torch.float64)
            self.kl_coef = torch.where(
                kls_d < self.target_kl / 1.5,
                self.kl_coef / 2.0,
                torch.where(kls_d > self.target_kl * 1.5, self.kl_coef * 2.0, self.kl_coef),
            )
        out["maml/kl_penalty"] = float(self.kl_coef.mean())
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"optim": self.optim.state_dict(), "kl_coef": self.kl_coef.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optim.load_state_dict(state["optim"])  # Adam moves its state to θ's device
        kl_coef = torch.as_tensor(state["kl_coef"], dtype=torch.float64)
        self.kl_coef = kl_coef.to(self.theta.device).clone()


def conjugate_gradient(
    hvp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int, tol: float = 1e-10
) -> torch.Tensor:
    """x ≈ A⁻¹ b for the symmetric positive definite A given as `hvp`."""
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = r @ r
    for _ in range(iters):
        ap = hvp(p)
        alpha = rr / (p @ ap).clamp(min=1e-30)
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = r @ r
        if rr_new < tol:
            break
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


class TRPOOuter:
    def __init__(
        self,
        spec: PolicySpec,
        theta: torch.nn.Parameter,
        *,
        max_kl: float,
        cg_iters: int,
        cg_damping: float,
        backtrack_ratio: float,
        max_backtracks: int,
        inner_lr: float,
        first_order: bool,
    ) -> None:
        self.spec, self.theta = spec, theta
        self.max_kl, self.cg_iters, self.damping = float(max_kl), int(cg_iters), float(cg_damping)
        self.backtrack_ratio, self.max_backtracks = float(backtrack_ratio), int(max_backtracks)
        self.inner_lr, self.first_order = float(inner_lr), bool(first_order)

    def _post(self, theta: torch.Tensor, pre: list[Samples]) -> torch.Tensor:
        return adapt(self.spec, theta, pre, self.inner_lr, self.first_order)[-1]

    def objective_and_kl(
        self, theta: torch.Tensor, pre: list[Samples], post: Samples, old_post: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        adapted = self._post(theta, pre)
        return (
            surrogate(self.spec, adapted, post).mean(),
            mean_kl(self.spec, old_post, adapted, post).mean(),
        )

    def step(
        self, pre: list[Samples], post: Samples, sampled_with: list[torch.Tensor]
    ) -> dict[str, float]:
        """One TRPO step; `sampled_with[-1]` the post-update parameters that sampled `post`."""
        theta = self.theta
        old_post = sampled_with[-1].detach()
        with torch.enable_grad():
            objective, _ = self.objective_and_kl(theta, pre, post, old_post)
            (g,) = torch.autograd.grad(objective, theta)

            _, kl = self.objective_and_kl(theta, pre, post, old_post)
            (grad_kl,) = torch.autograd.grad(kl, theta, create_graph=True)

            def hvp(v: torch.Tensor) -> torch.Tensor:
                (hv,) = torch.autograd.grad(grad_kl @ v, theta, retain_graph=True)
                return hv + self.damping * v

            direction = conjugate_gradient(hvp, g.detach(), self.cg_iters)
            shs = (direction @ hvp(direction)).clamp(min=1e-30)
        full = torch.sqrt(2.0 * self.max_kl / shs) * direction
        old = theta.detach().clone()
        objective = objective.detach()
        accepted, kl_after, new_obj = 0.0, 0.0, float(objective)
        for i in range(self.max_backtracks):
            cand = old + (self.backtrack_ratio**i) * full
            obj, kl = self.objective_and_kl(cand, pre, post, old_post)
            if float(obj.detach()) > float(objective) and float(kl.detach()) <= self.max_kl:
                with torch.no_grad():
                    theta.copy_(cand)
                accepted, kl_after, new_obj = 1.0, float(kl.detach()), float(obj.detach())
                break
        return {
            "loss/outer_first": float(-objective.detach()),
            "loss/outer": -new_obj,
            "maml/trpo_kl": kl_after,
            "maml/trpo_accepted": accepted,
        }

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state
