"""PEARL's networks: context encoder with a product-of-Gaussians posterior, twin Q, V, and the
tanh-Gaussian policy. Initialisation follows rlkit (fan-in uniform hidden weights, bias 0.1,
small uniform last layer) so learning curves match the reference.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
MIN_FACTOR_VARIANCE = 1e-7
LOG_2PI = math.log(2.0 * math.pi)


def fanin_init_(weight: torch.Tensor, fan_in: int) -> None:
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        weight.uniform_(-bound, bound)


class MLP(nn.Module):
    """ReLU MLP with rlkit's initialisation."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int, init_w: float = 3e-3):
        super().__init__()
        layers = []
        last = in_dim
        for h in hidden:
            layer = nn.Linear(last, h)
            fanin_init_(layer.weight, last)
            nn.init.constant_(layer.bias, 0.1)
            layers.append(layer)
            last = h
        self.hidden = nn.ModuleList(layers)
        self.last = nn.Linear(last, out_dim)
        nn.init.uniform_(self.last.weight, -init_w, init_w)
        nn.init.uniform_(self.last.bias, -init_w, init_w)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        # in place: a linear layer's backward needs its input, not its output, so the ReLU
        # may overwrite it (one activation buffer less per layer, the same numbers)
        for layer in self.hidden:
            x = F.relu(layer(x), inplace=True)
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.last(self.features(x))


class TwinQ(nn.Module):
    """Q1 and Q2 as one module: the first layer is one wide matmul, later layers one bmm.

    Same function and initialisation as two separate rlkit MLPs, at about half the kernel
    launches, which is where a 300-wide network spends its time on a CPU.
    """

    def __init__(self, in_dim: int, hidden: tuple[int, ...], init_w: float = 3e-3):
        super().__init__()
        if not hidden:
            raise ValueError("TwinQ needs at least one hidden layer")
        self.hidden_sizes = tuple(hidden)
        first = hidden[0]
        self.w0 = nn.Parameter(torch.empty(in_dim, 2 * first))
        self.b0 = nn.Parameter(torch.full((2 * first,), 0.1))
        fanin_init_(self.w0, in_dim)
        ws, bs = [], []
        last = first
        for h in hidden[1:]:
            w = torch.empty(2, last, h)
            fanin_init_(w, last)
            ws.append(nn.Parameter(w))
            bs.append(nn.Parameter(torch.full((2, 1, h), 0.1)))
            last = h
        self.ws = nn.ParameterList(ws)
        self.bs = nn.ParameterList(bs)
        self.w_out = nn.Parameter(torch.empty(2, last, 1).uniform_(-init_w, init_w))
        self.b_out = nn.Parameter(torch.empty(2, 1, 1).uniform_(-init_w, init_w))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [N, in] → [2, N] (Q1 and Q2)."""
        return self.forward_saving(x)[0]

    def forward_saving(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """(Q1 and Q2 [2, N], each layer's input): x, then the ReLU outputs [2, N, H] (the
        first a view of one [N, 2H] product), which bases/pearl/backprop.py's backward reads.
        The width-1 output layer is an elementwise product and a sum, which at these sizes
        is several times faster than a GEMM with one output column."""
        n = x.shape[0]
        h = F.relu(torch.addmm(self.b0, x, self.w0), inplace=True)  # [N, 2*H0]
        acts = [x, h.view(n, 2, -1).transpose(0, 1)]  # [2, N, H0]
        for w, b in zip(self.ws, self.bs, strict=True):
            acts.append(F.relu(torch.baddbmm(b, acts[-1], w), inplace=True))
        q = (acts[-1] * self.w_out.transpose(1, 2)).sum(-1) + self.b_out.view(2, 1)
        return q, acts


class TanhGaussianPolicy(nn.Module):
    """π(a|s,z) = tanh(u), u ~ N(μ, σ²); μ and log σ heads share the trunk."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], action_dim: int, init_w: float = 1e-3):
        super().__init__()
        self.trunk = MLP(in_dim, hidden, action_dim, init_w=init_w)
        last = hidden[-1] if hidden else in_dim
        self.log_std = nn.Linear(last, action_dim)
        nn.init.uniform_(self.log_std.weight, -init_w, init_w)
        nn.init.uniform_(self.log_std.bias, -init_w, init_w)

    def distribution(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk.features(x)
        mean = self.trunk.last(h)
        log_std = self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std

    def forward(
        self, x: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reparameterised sample: (action, pre_tanh, log_prob, mean, log_std)."""
        mean, log_std = self.distribution(x)
        # drawn from the (CPU) generator, then moved: the same numbers on every device
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype).to(mean.device)
        pre_tanh = mean + log_std.exp() * eps
        log_prob = tanh_gaussian_log_prob(pre_tanh, mean, log_std, eps=eps)
        return torch.tanh(pre_tanh), pre_tanh, log_prob, mean, log_std


def tanh_gaussian_log_prob(
    pre_tanh: torch.Tensor,
    mean: torch.Tensor,
    log_std: torch.Tensor,
    eps: torch.Tensor | None = None,
) -> torch.Tensor:
    """log density of a = tanh(u) for u ~ N(mean, exp(log_std)²), summed over action dims.

    Uses the exact identity log(1 - tanh(u)²) = 2 (log 2 - u - softplus(-2u)) instead of
    rlkit's `log(1 - tanh(u)² + 1e-6)`, so the density stays exact near the action bounds
    (a deliberate, documented deviation: the reference's epsilon biases log π there).
    """
    if eps is None:
        eps = (pre_tanh - mean) * torch.exp(-log_std)
    gauss = -0.5 * eps * eps - log_std - 0.5 * LOG_2PI
    log_det = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return (gauss - log_det).sum(-1)


def product_of_gaussians(
    mu: torch.Tensor, sigma_sq: torch.Tensor, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior over z from per-transition Gaussian factors along dim -2.

    mu, sigma_sq: [..., L, latent]; mask [..., L] drops padded factors. Returns the
    posterior mean and variance [..., latent]: var = 1 / Σ 1/σ², mean = var · Σ μ/σ²
    (PEARL has no prior factor in the product). A row whose factors are all masked gets
    the prior N(0, I), which is what an empty context means.
    """
    precision = 1.0 / sigma_sq.clamp_min(MIN_FACTOR_VARIANCE)
    if mask is None:  # every factor counts, so no row is empty (each precision is > 0)
        total = precision.sum(-2)
        var = 1.0 / total
        return var * (mu * precision).sum(-2), var
    precision = precision * mask.unsqueeze(-1).to(precision.dtype)
    total = precision.sum(-2)
    empty = total <= 0
    var = 1.0 / torch.where(empty, torch.ones_like(total), total)
    mean = torch.where(empty, torch.zeros_like(total), var * (mu * precision).sum(-2))
    return mean, var


def kl_to_standard_normal(mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, var) ‖ N(0, I)) summed over everything, as PEARL sums it over tasks."""
    return 0.5 * (var + mean * mean - 1.0 - torch.log(var)).sum()


class ContextEncoder(nn.Module):
    """Maps each context transition to a Gaussian factor over z (PEARL's information bottleneck)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], latent_dim: int):
        super().__init__()
        self.latent_dim = latent_dim
        self.net = MLP(in_dim, hidden, 2 * latent_dim)

    def posterior(
        self, context: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """context [..., L, in] → posterior (mean, var) [..., latent]."""
        # the MLP on the rows flattened to 2-D: `F.linear` then runs as one addmm per layer
        # (bias fused) where a 3-D input takes matmul and a separate bias add, and
        # backward has fewer reshapes; the same numbers
        params = self.net(context.reshape(-1, context.shape[-1]))
        params = params.view(*context.shape[:-1], params.shape[-1])
        mu = params[..., : self.latent_dim]
        sigma_sq = F.softplus(params[..., self.latent_dim :])
        return product_of_gaussians(mu, sigma_sq, mask)


def log_prob_from_parts(
    eps: torch.Tensor, log_std: torch.Tensor, pre_tanh: torch.Tensor, softplus_term: torch.Tensor
) -> torch.Tensor:
    """`tanh_gaussian_log_prob`'s arithmetic given its one transcendental term,
    `softplus_term = softplus(-2 pre_tanh)`, for collection (no gradients): only exactly
    rounded elementwise ops and a sum over the last dim remain, so a rollout computes
    `softplus_term` per step and this for whole trajectories at once, bit for bit alike.
    (Kept separate on purpose: routing `tanh_gaussian_log_prob` through it reorders the
    autograd graph, and so the float sums of its gradients, in training.)
    """
    gauss = -0.5 * eps * eps - log_std - 0.5 * LOG_2PI
    log_det = 2.0 * (math.log(2.0) - pre_tanh - softplus_term)
    return (gauss - log_det).sum(-1)
