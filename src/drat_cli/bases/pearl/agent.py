"""PEARL's agent: the networks and the two things collection needs, acting and inferring z."""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn import functional as F

from drat_cli.bases.pearl.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    MLP,
    ContextEncoder,
    TanhGaussianPolicy,
    TwinQ,
    log_prob_from_parts,
)


class PearlAgent(nn.Module):
    """Encoder q(z|c), policy π(a|s,z), twin Q(s,a,z), V(s,z) and its target V̄."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        latent_dim: int,
        net_size: int,
        net_depth: int,
        encoder_hidden: tuple[int, ...],
        use_next_obs_in_context: bool,
    ) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.latent_dim = obs_dim, action_dim, latent_dim
        self.use_next_obs = bool(use_next_obs_in_context)
        self.context_dim = obs_dim + action_dim + 1 + (obs_dim if self.use_next_obs else 0)
        hidden = (net_size,) * net_depth
        self.encoder = ContextEncoder(self.context_dim, tuple(encoder_hidden), latent_dim)
        self.policy = TanhGaussianPolicy(obs_dim + latent_dim, hidden, action_dim)
        self.qf = TwinQ(obs_dim + action_dim + latent_dim, hidden)
        self.vf = MLP(obs_dim + latent_dim, hidden, 1)
        self.target_vf = copy.deepcopy(self.vf)
        for p in self.target_vf.parameters():
            p.requires_grad_(False)

    def context_rows(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
    ) -> torch.Tensor:
        """Context transitions [..., ctx]: (s, a, r) or (s, a, r, s') as oyster concatenates."""
        parts = [obs, action, reward.unsqueeze(-1)]
        if self.use_next_obs:
            parts.append(next_obs)
        return torch.cat(parts, dim=-1)

    def sample_z(
        self,
        context: torch.Tensor,
        mask: torch.Tensor | None,
        generator: torch.Generator | None,
    ) -> torch.Tensor:
        """z ~ q(z | context) for each row of context [k, L, ctx]."""
        mean, var = self.encoder.posterior(context, mask)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype).to(mean.device)
        return mean + var.sqrt() * eps

    def act(
        self,
        obs: torch.Tensor,
        z: torch.Tensor,
        deterministic: bool,
        generator: torch.Generator | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action, pre-tanh action, log π(action)) for a batch of slots."""
        action, pre_tanh, parts = self.act_parts(obs, z, deterministic, generator)
        return action, pre_tanh, self.log_prob_of(pre_tanh, parts)

    def act_parts(
        self,
        obs: torch.Tensor,
        z: torch.Tensor,
        deterministic: bool,
        generator: torch.Generator | None,
        weights: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`act` with log π left for later: (action, pre-tanh action, parts [..., 3·A]).

        `parts` holds (eps, log σ, softplus(-2u)), the per-step inputs of the log-density;
        `log_prob_of(pre_tanh, parts)` turns any stack of them into log π, bit for bit what
        `act` returns (the same ops as `TanhGaussianPolicy.forward` and
        `tanh_gaussian_log_prob`, with the policy's layers called directly, not through
        `nn.Module.__call__`, which costs as much as the small matmuls themselves).
        """
        *hidden, (w_mean, b_mean), (w_std, b_std) = weights or self.policy_weights()
        h = torch.cat([obs, z], dim=-1)
        for w, b in hidden:
            h = F.relu(F.linear(h, w, b))
        mean = F.linear(h, w_mean, b_mean)
        log_std = F.linear(h, w_std, b_std).clamp(LOG_STD_MIN, LOG_STD_MAX)
        if deterministic:
            pre_tanh = mean
            eps = (pre_tanh - mean) * torch.exp(-log_std)
        else:
            eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype).to(mean.device)
            pre_tanh = mean + log_std.exp() * eps
        softplus_term = F.softplus(-2.0 * pre_tanh)
        return torch.tanh(pre_tanh), pre_tanh, torch.cat([eps, log_std, softplus_term], dim=-1)

    def policy_weights(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The policy's (weight, bias) pairs: hidden layers, mean head, log σ head. A rollout
        fetches them once and hands them to every `act_parts` call (valid while no one
        replaces the parameters, which training only updates in place, between rollouts)."""
        trunk = self.policy.trunk
        layers = [*trunk.hidden, trunk.last, self.policy.log_std]
        return [(layer.weight, layer.bias) for layer in layers]

    @staticmethod
    def log_prob_of(pre_tanh: torch.Tensor, parts: torch.Tensor) -> torch.Tensor:
        """log π from `act_parts`' pre-tanh action and parts, over any leading dims."""
        eps, log_std, softplus_term = parts.chunk(3, dim=-1)
        return log_prob_from_parts(eps, log_std, pre_tanh, softplus_term)
