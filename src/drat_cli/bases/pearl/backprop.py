"""Forward passes that keep what their backward needs, and those backward passes written out,
for PEARL's networks (docs/design.md, "PEARL's update, written out").

Why by hand: at the `cpu` preset's sizes (64-unit layers, about 1,000 rows) autograd's
bookkeeping and the GEMMs it picks for thin shapes cost as much as the arithmetic. Here each
product runs in the orientation that is fast for its shape, a width-1 layer is an
elementwise product, and no gradient is formed that no loss reads. The parameters are the
networks' own (`nn.Linear` weights `[out, in]`, `TwinQ`'s stacked ones), so checkpoints do
not change; tests/pearl_autograd_reference.py keeps the autograd version these passes are
checked against.

Conventions: `acts[i]` is the input of layer i (`acts[0]` the network's input, later ones
the ReLU outputs, which are also the masks of the ReLU's backward); a backward pass takes
the gradient with respect to the last layer's pre-activation and returns weight gradients
in the parameters' own layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from drat_cli.bases.pearl.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    MIN_FACTOR_VARIANCE,
    MLP,
    ContextEncoder,
    TanhGaussianPolicy,
    TwinQ,
    tanh_gaussian_log_prob,
)

Layer = tuple[torch.Tensor, torch.Tensor]  # (weight [out, in], bias [out])
_relu_backward = torch.ops.aten.threshold_backward


def mlp_layers(net: MLP) -> list[Layer]:
    return [(layer.weight, layer.bias) for layer in [*net.hidden, net.last]]


def linear_grads(g: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(∂/∂W, ∂/∂b) of y = x Wᵀ + b given g = ∂/∂y: gᵀx, formed so that the GEMM's output
    has its wide side as columns (an output of width 9 or 10 is 3-4× slower otherwise)."""
    if g.shape[1] >= x.shape[1]:
        gw = torch.mm(x.t(), g).t().contiguous()
    else:
        gw = torch.mm(g.t(), x)
    return gw, g.sum(0)


def mlp_forward(x: torch.Tensor, layers: list[Layer]) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """ReLU hidden layers, a linear last layer: (output, acts)."""
    acts = [x]
    for w, b in layers[:-1]:
        x = torch.addmm(b, x, w.t()).relu_()
        acts.append(x)
    w, b = layers[-1]
    return torch.addmm(b, x, w.t()), acts


def mlp_backward(
    g: torch.Tensor, acts: list[torch.Tensor], layers: list[Layer]
) -> list[torch.Tensor]:
    """g = ∂L/∂(last pre-activation) → [∂W0, ∂b0, ∂W1, …] (no layer's input needs its
    gradient: every network's input here is data or a detached latent)."""
    grads: list[torch.Tensor] = []
    for i in range(len(layers) - 1, -1, -1):
        w, _ = layers[i]
        gw, gb = linear_grads(g, acts[i])
        grads[:0] = [gw, gb]
        if i > 0:
            g = _relu_backward(torch.mm(g, w), acts[i], 0)
    return grads


# -- twin Q -----------------------------------------------------------------------------


def twin_q_backward(
    qf: TwinQ, gq: torch.Tensor, acts: list[torch.Tensor], weights: bool = True
) -> tuple[list[torch.Tensor] | None, torch.Tensor]:
    """gq = ∂L/∂(Q1, Q2) [2, N] → (gradients of w0, b0, ws…, bs…, w_out, b_out, or None
    when `weights` is False; ∂L/∂(first pre-activation) [N, 2H], whose product with the
    rows of w0 gives the gradient of any input column)."""
    h = acts[-1]
    g3 = gq.unsqueeze(-1)  # [2, N, 1]
    gw_out = torch.bmm(g3.transpose(1, 2), h).transpose(1, 2).contiguous() if weights else None
    gb_out = gq.sum(1).view(2, 1, 1) if weights else None
    g = _relu_backward(g3 * qf.w_out.transpose(1, 2), h, 0)
    gws: list[torch.Tensor] = []
    gbs: list[torch.Tensor] = []
    for k in range(len(qf.ws) - 1, -1, -1):
        x = acts[k + 1]
        if weights:
            gws.insert(0, torch.bmm(x.transpose(1, 2), g))
            gbs.insert(0, g.sum(1, keepdim=True))
        g = _relu_backward(torch.bmm(g, qf.ws[k].transpose(1, 2)), x, 0)
    n = g.shape[1]
    g0 = g.transpose(0, 1).reshape(n, -1)  # [N, 2H], the layout of the first layer's output
    if not weights:
        return None, g0
    gw0 = torch.mm(acts[0].t(), g0)
    assert gw_out is not None and gb_out is not None
    return [gw0, g0.sum(0), *gws, *gbs, gw_out, gb_out], g0


def twin_q_params(qf: TwinQ) -> list[torch.Tensor]:
    """In `twin_q_backward`'s order."""
    return [qf.w0, qf.b0, *qf.ws, *qf.bs, qf.w_out, qf.b_out]


# -- the context encoder's posterior ----------------------------------------------------


@dataclass
class PosteriorPass:
    """What the encoder's backward needs from its forward pass."""

    acts: list[torch.Tensor]
    mu: torch.Tensor  # [S, L, latent]
    raw: torch.Tensor  # [S, L, latent], the pre-softplus variance
    clipped: torch.Tensor  # [S, L, latent] bool: σ² below MIN_FACTOR_VARIANCE
    precision: torch.Tensor  # [S, L, latent]
    weighted: torch.Tensor  # [S, latent]: Σ μ/σ²
    eps: torch.Tensor  # [S, latent], z's noise


def posterior_forward(
    encoder: ContextEncoder, context: torch.Tensor, eps_from: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, PosteriorPass]:
    """`ContextEncoder.posterior` (no mask) and z = mean + σ·ε: (mean, var, z, pass)."""
    latent = encoder.latent_dim
    params, acts = mlp_forward(context.reshape(-1, context.shape[-1]), mlp_layers(encoder.net))
    params = params.view(*context.shape[:-1], params.shape[-1])
    mu, raw = params[..., :latent], params[..., latent:]
    sigma_sq = F.softplus(raw)
    clipped = sigma_sq < MIN_FACTOR_VARIANCE
    precision = 1.0 / sigma_sq.clamp_min(MIN_FACTOR_VARIANCE)
    var = 1.0 / precision.sum(-2)
    weighted = (mu * precision).sum(-2)
    mean = var * weighted
    eps = torch.randn(mean.shape, generator=eps_from).to(mean.device)
    z = mean + var.sqrt() * eps
    return mean, var, z, PosteriorPass(acts, mu, raw, clipped, precision, weighted, eps)


def posterior_backward(
    encoder: ContextEncoder,
    passed: PosteriorPass,
    mean: torch.Tensor,
    var: torch.Tensor,
    g_z: torch.Tensor,
    kl_weight: float,
) -> list[torch.Tensor]:
    """The encoder's parameter gradients of (z · g_z) + kl_weight · KL(q(z|c) ‖ N(0, I))."""
    g_mean = g_z + kl_weight * mean
    g_var = g_z * passed.eps * 0.5 / var.sqrt() + kl_weight * 0.5 * (1.0 - 1.0 / var)
    g_var = g_var + g_mean * passed.weighted  # mean = var · Σ μ/σ²
    g_weighted = (g_mean * var).unsqueeze(-2)
    g_total = (-g_var * var * var).unsqueeze(-2)  # var = 1 / Σ 1/σ²
    prec = passed.precision
    g_prec = g_total + g_weighted * passed.mu
    g_sigma_sq = (-g_prec * prec * prec).masked_fill_(passed.clipped, 0.0)
    g_raw = g_sigma_sq * torch.sigmoid(passed.raw)
    g = torch.cat([g_weighted * prec, g_raw], dim=-1)
    return mlp_backward(g.reshape(-1, g.shape[-1]), passed.acts, mlp_layers(encoder.net))


# -- the tanh-Gaussian policy ------------------------------------------------------------


@dataclass
class PolicyPass:
    acts: list[torch.Tensor]  # the trunk's hidden layers' inputs and its last ReLU output
    log_std_raw: torch.Tensor
    eps: torch.Tensor


def policy_layers(policy: TanhGaussianPolicy) -> list[Layer]:
    """The trunk's hidden layers, the mean head, the log σ head."""
    return [*mlp_layers(policy.trunk), (policy.log_std.weight, policy.log_std.bias)]


def policy_forward(
    policy: TanhGaussianPolicy, x: torch.Tensor, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, PolicyPass]:
    """`TanhGaussianPolicy.forward`: (action, pre_tanh, log_prob, mean, log_std, pass)."""
    *trunk, (w_std, b_std) = policy_layers(policy)
    mean, acts = mlp_forward(x, trunk)  # acts[-1]: the trunk's last ReLU output, both heads' input
    raw = torch.addmm(b_std, acts[-1], w_std.t())
    log_std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
    eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype).to(mean.device)
    pre_tanh = mean + log_std.exp() * eps
    log_prob = tanh_gaussian_log_prob(pre_tanh, mean, log_std, eps=eps)
    action = torch.tanh(pre_tanh)
    return action, pre_tanh, log_prob, mean, log_std, PolicyPass(acts, raw, eps)


def policy_backward(
    policy: TanhGaussianPolicy,
    passed: PolicyPass,
    action: torch.Tensor,
    pre_tanh: torch.Tensor,
    log_std: torch.Tensor,
    g_log_prob: float,
    g_action: torch.Tensor,
    g_mean_extra: torch.Tensor,
    g_log_std_extra: torch.Tensor,
) -> list[torch.Tensor]:
    """Parameter gradients (in `policy_layers` order, weight then bias) of a loss with
    ∂L/∂log π = g_log_prob on every row, ∂L/∂action = g_action, and direct gradients on
    the mean and log σ (the regularisers)."""
    # log π = Σ (−ε²/2 − log σ − log 2π / 2 − 2 (log 2 − u − softplus(−2u))), u = μ + σ ε
    g_u = g_log_prob * (2.0 - 4.0 * torch.sigmoid(-2.0 * pre_tanh))
    g_u = g_u + g_action * (1.0 - action * action)
    g_mean = g_u + g_mean_extra
    g_log_std = g_u * log_std.exp() * passed.eps - g_log_prob + g_log_std_extra
    raw = passed.log_std_raw
    g_log_std = g_log_std.masked_fill_((raw < LOG_STD_MIN) | (raw > LOG_STD_MAX), 0.0)
    *hidden, (w_mean, _), (w_std, _) = policy_layers(policy)
    h = passed.acts[-1]
    gw_mean, gb_mean = linear_grads(g_mean, h)
    gw_std, gb_std = linear_grads(g_log_std, h)
    g_h = torch.addmm(torch.mm(g_mean, w_mean), g_log_std, w_std)
    g_h = _relu_backward(g_h, h, 0)
    return [*mlp_backward(g_h, passed.acts[:-1], hidden), gw_mean, gb_mean, gw_std, gb_std]


def policy_params(policy: TanhGaussianPolicy) -> list[torch.Tensor]:
    """In `policy_backward`'s order."""
    return [p for layer in policy_layers(policy) for p in layer]
