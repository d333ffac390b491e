"""PEARL's agent: the networks and the two things collection needs, acting and inferring z."""

from __future__ import annotations

import copy

import torch
from torch import nn

from drat_cli.bases.pearl.networks import (
    MLP,
    ContextEncoder,
    TanhGaussianPolicy,
    TwinQ,
    tanh_gaussian_log_prob,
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
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + var.sqrt() * eps

    def act(
        self,
        obs: torch.Tensor,
        z: torch.Tensor,
        deterministic: bool,
        generator: torch.Generator | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action, pre-tanh action, log π(action)) for a batch of slots."""
        x = torch.cat([obs, z], dim=-1)
        if deterministic:
            mean, log_std = self.policy.distribution(x)
            return torch.tanh(mean), mean, tanh_gaussian_log_prob(mean, mean, log_std)
        action, pre_tanh, log_prob, _, _ = self.policy(x, generator)
        return action, pre_tanh, log_prob
