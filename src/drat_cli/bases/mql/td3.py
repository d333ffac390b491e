"""TD3 (Fujimoto et al. 2018) on history batches, with MQL's per-sample weights β and its
proximal term (docs/design.md, "The MQL base").

One call of `TD3.train(n)` takes n steps; the policy and the targets move on every
`policy_freq`-th of them, counted from the call's first step (as the reference code
counts), so meta-training and each adaptation phase start with a policy step.
Batches come on the networks' device; the target policy's noise is drawn on the CPU from
the run's generator and moved there.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch.nn import functional as F

from drat_cli.bases.mql.history import Batch
from drat_cli.bases.mql.networks import Actor, Nets, TwinCritic
from drat_cli.device import randn_like_on


def td3_target(
    actor_target: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    critic_target: Callable[..., tuple[torch.Tensor, torch.Tensor]],
    batch: Batch,
    gamma: float,
    policy_noise: float,
    noise_clip: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """y = r + γ (1 − d) min(Q̄1, Q̄2)(s', clip(π̄(s') + clip(ε, ±c), ±1)), ε ~ N(0, σ²),
    the targets' contexts read from the window shifted by one step."""
    with torch.no_grad():
        a = actor_target(batch.next_obs, batch.next_history)
        eps = randn_like_on(a.shape, generator, a) * policy_noise
        a_next = (a + eps.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)
        q1, q2 = critic_target(batch.next_obs, a_next, batch.next_history)
        mask = (~batch.terminal).to(q1.dtype)
        return batch.reward + gamma * mask * torch.min(q1, q2)


def prox_penalty(model: torch.nn.Module, anchor: torch.nn.Module) -> torch.Tensor:
    """‖θ − θ_anchor‖² over all parameters (the anchor is not differentiated)."""
    total = torch.zeros((), device=next(model.parameters()).device)
    for p, q in zip(model.parameters(), anchor.parameters(), strict=True):
        total = total + (p - q.detach()).pow(2).sum()
    return total


def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """target ← (1 − τ) target + τ source, as `t.mul_(1 − τ).add_(s, alpha=τ)` per tensor
    (the same roundings; not `lerp`, which rounds otherwise), one foreach op each."""
    with torch.no_grad():
        targets: list[torch.Tensor] = list(target.parameters())
        sources: list[torch.Tensor] = list(source.parameters())
        torch._foreach_mul_(targets, 1.0 - tau)
        torch._foreach_add_(targets, sources, alpha=tau)


class TD3:
    """The optimisers and the update rule over a set of `Nets`."""

    def __init__(
        self,
        nets: Nets,
        lr: float,
        gamma: float,
        tau: float,
        policy_noise: float,
        noise_clip: float,
        policy_freq: int,
    ) -> None:
        self.nets = nets
        self.gamma, self.tau = float(gamma), float(tau)
        self.policy_noise, self.noise_clip = float(policy_noise), float(noise_clip)
        self.policy_freq = int(policy_freq)
        # foreach: bit for bit the single-tensor loop (CPU's default), in a few ops
        self.actor_opt = torch.optim.Adam(nets.actor.parameters(), lr=lr, foreach=True)
        self.critic_opt = torch.optim.Adam(nets.critic.parameters(), lr=lr, foreach=True)

    def train(
        self,
        steps: int,
        draw: Callable[[], Batch],
        generator: torch.Generator,
        beta: Callable[[Batch], torch.Tensor] | None = None,
        prox: tuple[Actor, TwinCritic, float] | None = None,
    ) -> dict[str, float]:
        """`steps` updates on batches from `draw()`; `beta(batch)` weighs each sample's
        critic and actor loss (None: 1), `prox = (actor₀, critic₀, λ)` adds λ‖θ − θ₀‖²."""
        n = self.nets
        sums = {"critic": 0.0, "actor": 0.0, "beta": 0.0, "prox_critic": 0.0, "prox_actor": 0.0}
        actor_steps = 0
        for it in range(int(steps)):
            batch = draw()
            w = beta(batch) if beta is not None else None
            y = td3_target(
                n.actor_target,
                n.critic_target,
                batch,
                self.gamma,
                self.policy_noise,
                self.noise_clip,
                generator,
            )
            q1, q2 = n.critic(batch.obs, batch.action, batch.history)
            per_sample = F.mse_loss(q1, y, reduction="none") + F.mse_loss(q2, y, reduction="none")
            critic_loss = (per_sample if w is None else per_sample * w).mean()
            sums["critic"] += float(critic_loss.detach())
            if w is not None:
                sums["beta"] += float(w.mean())
            if prox is not None:
                penalty = prox_penalty(n.critic, prox[1])
                sums["prox_critic"] += float(penalty.detach())
                critic_loss = critic_loss + prox[2] * penalty
            self.critic_opt.zero_grad()
            critic_loss.backward()
            self.critic_opt.step()
            if it % self.policy_freq != 0:
                continue
            q = n.critic.first(batch.obs, n.actor(batch.obs, batch.history), batch.history)
            actor_loss = -(q if w is None else q * w).mean()
            sums["actor"] += float(actor_loss.detach())
            if prox is not None:
                penalty = prox_penalty(n.actor, prox[0])
                sums["prox_actor"] += float(penalty.detach())
                actor_loss = actor_loss + prox[2] * penalty
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            soft_update(n.critic_target, n.critic, self.tau)
            soft_update(n.actor_target, n.actor, self.tau)
            actor_steps += 1
        steps = max(int(steps), 1)
        return {
            "critic": sums["critic"] / steps,
            "actor": sums["actor"] / max(actor_steps, 1),
            "beta": sums["beta"] / steps,
            "prox_critic": sums["prox_critic"] / steps,
            "prox_actor": sums["prox_actor"] / max(actor_steps, 1),
        }

    def state_dict(self) -> dict[str, object]:
        return {"actor": self.actor_opt.state_dict(), "critic": self.critic_opt.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.actor_opt.load_state_dict(state["actor"])
        self.critic_opt.load_state_dict(state["critic"])
