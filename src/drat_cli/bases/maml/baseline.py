"""MAML's per-task linear feature baseline and its advantages (ProMP's LinearFeatureBaseline).

Features of a state at step t of a trajectory of horizon T: [o, o², τ, τ², τ³, 1] with
o clipped to ±10 and τ = t / T. Per task the coefficients are the ridge-regression fit to
the discounted returns of the task's batch (regulariser `reg`, raised ×10 up to 5 times
while the solution is not finite, as ProMP does); fitted first, then evaluated on the same
batch (ProMP's order). Advantages are GAE(λ) with λ = 1 by default, which is the
discounted return minus the baseline, then normalised per task.
"""

from __future__ import annotations

import numpy as np
import torch

OBS_CLIP = 10.0


def features(obs: torch.Tensor, step: torch.Tensor, horizon: int) -> torch.Tensor:
    """`[..., 2·d + 4]` features of observations `[..., d]` at steps `[...]`."""
    o = obs.clamp(-OBS_CLIP, OBS_CLIP)
    tau = (step.to(o.dtype) / float(horizon)).unsqueeze(-1)
    return torch.cat([o, o * o, tau, tau**2, tau**3, torch.ones_like(tau)], dim=-1)


def n_features(obs_dim: int) -> int:
    return 2 * obs_dim + 4


def fit(feats: np.ndarray, returns: np.ndarray, mask: np.ndarray, reg: float = 1e-5) -> np.ndarray:
    """Ridge coefficients `[K, F]` per task from features `[K, N, F]`, targets `[K, N]` and the
    mask of valid rows `[K, N]`: argmin_c ‖m ⊙ (F c − y)‖² + reg ‖c‖² (float64)."""
    f = np.asarray(feats, dtype=np.float64) * np.asarray(mask, dtype=np.float64)[..., None]
    y = np.asarray(returns, dtype=np.float64) * np.asarray(mask, dtype=np.float64)
    gram = np.einsum("knf,kng->kfg", f, f)
    rhs = np.einsum("knf,kn->kf", f, y)
    eye = np.eye(f.shape[-1])
    out = np.zeros(rhs.shape)
    for k in range(f.shape[0]):
        r = float(reg)
        for _ in range(5):
            c = np.linalg.lstsq(gram[k] + r * eye, rhs[k], rcond=None)[0]
            if np.all(np.isfinite(c)):
                break
            r *= 10.0
        out[k] = np.nan_to_num(c)
    return out


def discounted_returns(reward: torch.Tensor, valid: torch.Tensor, gamma: float) -> torch.Tensor:
    """G_t = Σ_{u ≥ t} γ^{u−t} r_u over `[..., T]`, 0 on padded steps."""
    r = torch.where(valid, reward, torch.zeros_like(reward))
    out = torch.zeros_like(r)
    acc = torch.zeros_like(r[..., 0])
    for t in range(r.shape[-1] - 1, -1, -1):
        acc = r[..., t] + gamma * acc
        out[..., t] = acc
    return torch.where(valid, out, torch.zeros_like(out))


def gae(
    reward: torch.Tensor,
    value: torch.Tensor,
    valid: torch.Tensor,
    gamma: float,
    lam: float = 1.0,
) -> torch.Tensor:
    """GAE(λ) advantages `[..., T]` for trajectories that end where `valid` does: the value
    after the last valid step is 0 (a terminal state, or the horizon, as ProMP treats it)."""
    v = torch.where(valid, value, torch.zeros_like(value))
    v_next = torch.cat([v[..., 1:], torch.zeros_like(v[..., :1])], dim=-1)
    delta = torch.where(valid, reward + gamma * v_next - v, torch.zeros_like(v))
    out = torch.zeros_like(delta)
    acc = torch.zeros_like(delta[..., 0])
    for t in range(delta.shape[-1] - 1, -1, -1):
        acc = delta[..., t] + gamma * lam * acc
        out[..., t] = acc
    return torch.where(valid, out, torch.zeros_like(out))


def normalise(
    adv: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-task normalised advantages over the valid entries of `[K, N]`, with the mean and
    std `[K]` used (so other rows of the task can be put on the same scale)."""
    m = mask.to(adv.dtype)
    n = m.sum(-1).clamp(min=1.0)
    mean = (adv * m).sum(-1) / n
    var = (((adv - mean[:, None]) * m) ** 2).sum(-1) / n
    std = var.sqrt() + 1e-8
    return (adv - mean[:, None]) / std[:, None] * m, mean, std
