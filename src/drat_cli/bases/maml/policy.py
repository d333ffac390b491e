"""MAML's policy: a Gaussian MLP (tanh hidden layers, state-independent log-std) whose
parameters live in one flat vector, so that adapted parameters of many tasks are one
`[K, P]` tensor and one batched forward serves every task (docs/design.md, "MAML").

Every function here takes the flat parameters θ `[P]` or a stack `[K, P]` (one row per
task, observations then `[K, N, obs_dim]`): the layers are batched matrix products, the
equivalent of `torch.func.vmap` over stacked parameters, differentiable to any order.
Actions are the unsquashed Gaussian samples; the environment receives them clipped to
[−1, 1], and every log-probability is of the unclipped sample (what the ratios need).
The parameters may live on any device (`run.device`); noise is drawn on the CPU from the
run's generator and moved, so CPU runs keep their numbers and a GPU run its streams.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from drat_cli.device import randn_like_on

LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class PolicySpec:
    """Layer sizes of the policy and where each weight lives in the flat vector."""

    obs_dim: int
    action_dim: int
    hidden: tuple[int, ...] = (64, 64)

    @property
    def layers(self) -> list[tuple[int, int]]:
        """(fan_in, fan_out) of every linear layer, the mean head last."""
        sizes = [self.obs_dim, *self.hidden, self.action_dim]
        return list(zip(sizes[:-1], sizes[1:], strict=True))

    @property
    def size(self) -> int:
        return sum(i * o + o for i, o in self.layers) + self.action_dim

    def init(self, generator: torch.Generator, init_std: float = 1.0) -> torch.Tensor:
        """θ `[P]`: Glorot-uniform weights, zero biases, log σ = log(init_std) (ProMP's)."""
        parts = []
        for fan_in, fan_out in self.layers:
            bound = math.sqrt(6.0 / (fan_in + fan_out))
            w = (torch.rand(fan_out, fan_in, generator=generator) * 2.0 - 1.0) * bound
            parts += [w.reshape(-1), torch.zeros(fan_out)]
        parts.append(torch.full((self.action_dim,), math.log(init_std)))
        return torch.cat(parts)


def distribution(
    spec: PolicySpec, theta: torch.Tensor, obs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean `[..., N, A]` and log σ (broadcast to it) of π_θ(·|obs).

    θ `[P]` with obs `[N, d]` (or any `[..., d]`), or θ `[K, P]` with obs `[K, N, d]`."""
    lead = theta.shape[:-1]
    at = 0
    h = obs
    n_layers = len(spec.layers)
    for i, (fan_in, fan_out) in enumerate(spec.layers):
        w = theta[..., at : at + fan_in * fan_out].reshape(*lead, fan_out, fan_in)
        at += fan_in * fan_out
        b = theta[..., at : at + fan_out]
        at += fan_out
        h = torch.matmul(h, w.transpose(-1, -2)) + b.unsqueeze(-2)
        if i < n_layers - 1:
            h = torch.tanh(h)
    log_std = theta[..., at : at + spec.action_dim].unsqueeze(-2)
    return h, log_std.expand_as(h)


def gaussian_log_prob(
    action: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """log N(action; mean, diag σ²) summed over the last dim."""
    z = (action - mean) * torch.exp(-log_std)
    return -0.5 * (z * z).sum(-1) - log_std.sum(-1) - 0.5 * action.shape[-1] * LOG_2PI


def log_prob(
    spec: PolicySpec, theta: torch.Tensor, obs: torch.Tensor, action: torch.Tensor
) -> torch.Tensor:
    """log π_θ(action | obs) of unclipped actions, `[..., N]`."""
    mean, log_std = distribution(spec, theta, obs)
    return gaussian_log_prob(action, mean, log_std)


def gaussian_kl(
    mean_p: torch.Tensor, log_std_p: torch.Tensor, mean_q: torch.Tensor, log_std_q: torch.Tensor
) -> torch.Tensor:
    """KL(p ‖ q) of diagonal Gaussians, summed over the last dim."""
    var_p, var_q = torch.exp(2.0 * log_std_p), torch.exp(2.0 * log_std_q)
    return (log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2.0 * var_q) - 0.5).sum(-1)


@torch.no_grad()
def sample(
    spec: PolicySpec, theta: torch.Tensor, obs: torch.Tensor, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """(unclipped action, its log-probability) for every observation; one forward."""
    mean, log_std = distribution(spec, theta, obs)
    eps = randn_like_on(mean.shape, generator, mean)
    action = mean + torch.exp(log_std) * eps
    logp = -0.5 * (eps * eps).sum(-1) - log_std.sum(-1) - 0.5 * spec.action_dim * LOG_2PI
    return action, logp
