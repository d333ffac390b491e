"""The pure estimator functions against plain-Python references and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drat_cli.targets import (
    dr_values,
    drae_weights,
    is_values,
    log_ratio_to_weight,
    next_values,
    off_policy_values,
    policy_ratio,
    rho_l_update,
    rho_var,
)


def loop_reference(rewards, values, q, rho, w, boot, gamma, dones, control_variate=True):
    """Element-by-element Python floats: the recursion as docs/design.md writes it (Eq. 5)."""
    b_n, h_n = len(rewards), len(rewards[0])
    out = [[0.0] * h_n for _ in range(b_n)]
    for b in range(b_n):
        for t in reversed(range(h_n)):
            nxt = boot[b] if t == h_n - 1 else out[b][t + 1]
            if dones is not None and dones[b][t]:
                nxt = 0.0
            if control_variate:
                out[b][t] = values[b][t] + rho[b][t] * (
                    rewards[b][t] + gamma * w[b][t] * nxt - q[b][t]
                )
            else:
                out[b][t] = rho[b][t] * (rewards[b][t] + gamma * w[b][t] * nxt)
    return out


def random_inputs(b, h, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    r = torch.randn(b, h, generator=g, dtype=torch.float64)
    v = torch.randn(b, h, generator=g, dtype=torch.float64)
    q = torch.randn(b, h, generator=g, dtype=torch.float64)
    rho = torch.rand(b, h, generator=g, dtype=torch.float64) * 2.0
    w = torch.rand(b, h, generator=g, dtype=torch.float64) * 1.5
    boot = torch.randn(b, generator=g, dtype=torch.float64)
    dones = torch.rand(b, h, generator=g) < 0.2
    return [x.to(dtype) for x in (r, v, q, rho, w, boot)] + [dones]


@pytest.mark.parametrize("h", [1, 2, 7])
@pytest.mark.parametrize("with_dones", [False, True])
def test_dr_and_is_values_match_loop(h, with_dones):
    r, v, q, rho, w, boot, dones = random_inputs(9, h, seed=h)
    dones = dones if with_dones else None
    gamma = 0.93
    lists = [x.tolist() for x in (r, v, q, rho, w, boot)]
    d_list = dones.tolist() if dones is not None else None
    ref_dr = torch.tensor(loop_reference(*lists, gamma, d_list), dtype=torch.float64)
    ref_is = torch.tensor(
        loop_reference(*lists, gamma, d_list, control_variate=False), dtype=torch.float64
    )
    out_dr = dr_values(r, v, q, rho, w, boot, gamma, dones)
    out_is = is_values(r, rho, w, boot, gamma, dones)
    assert out_dr.shape == (9, h) and out_dr.dtype == torch.float64
    torch.testing.assert_close(out_dr, ref_dr, rtol=0, atol=1e-10)
    torch.testing.assert_close(out_is, ref_is, rtol=0, atol=1e-10)


def test_dones_cut_the_bootstrap():
    """A done at the last step makes the result independent of the bootstrap value."""
    r, v, q, rho, w, boot, _ = random_inputs(4, 3, seed=5)
    dones = torch.zeros(4, 3, dtype=torch.bool)
    dones[:, 2] = True
    a = dr_values(r, v, q, rho, w, boot, 0.9, dones)
    b = dr_values(r, v, q, rho, w, boot + 100.0, 0.9, dones)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    c = dr_values(r, v, q, rho, w, boot + 100.0, 0.9, None)
    assert (c - a).abs().min() > 1e-3  # without the done the bootstrap does matter


def test_float32_matches_float64():
    r, v, q, rho, w, boot, dones = random_inputs(16, 6, seed=3)
    ref = dr_values(r, v, q, rho, w, boot, 0.99, dones)
    f32 = [x.float() for x in (r, v, q, rho, w, boot)]
    out = dr_values(*f32, 0.99, dones)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)
    out_is = is_values(f32[0], f32[3], f32[4], f32[5], 0.99, dones)
    torch.testing.assert_close(
        out_is.double(), is_values(r, rho, w, boot, 0.99, dones), rtol=1e-5, atol=1e-5
    )


def test_next_values():
    est = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    boot = torch.tensor([7.0, 8.0])
    dones = torch.tensor([[False, True, False], [False, False, True]])
    expected = torch.tensor([[2.0, 0.0, 7.0], [5.0, 6.0, 0.0]])
    torch.testing.assert_close(next_values(est, boot, dones), expected)
    torch.testing.assert_close(next_values(est, boot)[:, -1], boot)


def test_policy_ratio_clamps_and_kills_nan():
    log_pi = torch.tensor([0.0, 10.0, -math.inf, -math.inf, math.inf])
    blogp = torch.tensor([1.0, 0.0, 0.0, -math.inf, 0.0])
    rho, clipped = policy_ratio(log_pi, blogp, max_log_rho=3.0)
    expected = torch.tensor([math.exp(-1.0), math.exp(3.0), 0.0, 0.0, math.exp(3.0)])
    torch.testing.assert_close(rho, expected)
    assert clipped.tolist() == [False, True, False, False, True]


def test_log_ratio_to_weight_bounds():
    x = torch.tensor([-math.inf, -1e6, -2.0, 0.0, 0.5, 1e6, math.inf, math.nan])
    w = log_ratio_to_weight(x, 0.2, 1.0)
    expected = torch.tensor([0.2, 0.2, 0.2, 1.0, 1.0, 1.0, 1.0, 0.2])
    torch.testing.assert_close(w, expected)
    w0 = log_ratio_to_weight(x, 0.0, 1.0)
    assert w0[0] == 0.0 and w0[1] == 0.0 and abs(float(w0[2]) - math.exp(-2.0)) < 1e-7
    with pytest.raises(ValueError):
        log_ratio_to_weight(x, 0.5, 0.1)


def test_drae_weight_closed_form_gaussian():
    """p^j = N(μ, diag s²): ratio to N(s'; s', σ) is Π(σ/s_k) · exp(−½ Σ z_k²)."""
    rng = np.random.default_rng(0)
    d, n = 3, 50
    mu = rng.normal(size=(n, d))
    s = rng.uniform(0.2, 1.0, size=(n, d))
    y = mu + s * rng.normal(size=(n, d)) * 0.5
    z = (y - mu) / s
    log_p = np.sum(-0.5 * z**2 - np.log(s) - 0.5 * np.log(2 * np.pi), axis=-1)
    sigma = 0.15  # below every s, so the unclipped ratio is ≤ 1
    ratio = np.prod(sigma / s, axis=-1) * np.exp(-0.5 * np.sum(z**2, axis=-1))
    assert ratio.max() <= 1.0
    for rho_l in (0.0, 0.01):
        w = drae_weights(torch.tensor(log_p), sigma, d, rho_l=rho_l)
        np.testing.assert_allclose(w.numpy(), np.clip(ratio, rho_l, 1.0), rtol=1e-10)
    w_pd = drae_weights(torch.tensor(log_p), sigma, d, rho_l=0.0, log_ratio="per_dim")
    np.testing.assert_allclose(w_pd.numpy(), np.clip(ratio ** (1.0 / d), 0, 1), rtol=1e-10)
    assert float(w_pd.mean()) > float(torch.tensor(ratio).mean())  # per_dim is less tiny


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_drae_weight_extremes_are_finite(dtype):
    log_p = torch.tensor([-1e6, 1e6, -math.inf, math.inf, math.nan, 0.0], dtype=dtype)
    for sigma in (1e-4, 0.05, 3.0):
        for mode in ("joint", "per_dim"):
            w = drae_weights(log_p, sigma, 400, rho_l=0.05, rho_max=1.0, log_ratio=mode)
            assert w.dtype == dtype
            assert torch.isfinite(w).all()
            assert (w >= 0.05).all() and (w <= 1.0).all()
            assert float(w[0]) == pytest.approx(0.05) and float(w[1]) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        drae_weights(log_p, 0.1, 4, rho_l=0.0, log_ratio="bogus")


def test_rho_var_hand_computation():
    gamma = 0.5
    rho = torch.tensor([2.0, 1.0, 0.5, 1.0, 3.0])
    v_t = torch.tensor([1.0, 2.0, 0.5, 1.0, 1.0])
    v_next = torch.tensor([3.0, 1.0, 2.0, 1.0, 1.0])
    v_dr_next = torch.tensor([2.0, -4.0, 1.0, 1e-9, 0.0])
    values, keep = rho_var(rho, v_t, v_next, v_dr_next, gamma)
    # (2·0.5·3 − 1)/(0.5·2·2) = 2/2 = 1; (1·0.5·1 − 2)/(0.5·1·−4) = −1.5/−2 = 0.75;
    # (0.5·0.5·2 − 0.5)/(0.5·0.5·1) = 0/0.25 = 0; the last two denominators are < 1e-8.
    assert keep.tolist() == [True, True, True, False, False]
    torch.testing.assert_close(values, torch.tensor([1.0, 0.75, 0.0, 0.0, 0.0]))
    assert rho_l_update([values], [keep]) == pytest.approx((1.0 + 0.75 + 0.0) / 3)
    # clipping to [0, 1] happens in the mean
    vals = torch.tensor([3.0, -2.0, 0.5, 100.0])
    assert rho_l_update([vals], [torch.tensor([True, True, True, False])]) == pytest.approx(0.5)
    assert rho_l_update([vals], [torch.zeros(4, dtype=torch.bool)]) is None
    # several batches: one mean over all their kept transitions
    both = rho_l_update([values, vals], [keep, torch.tensor([True, True, True, False])])
    assert both == pytest.approx((1.0 + 0.75 + 0.0 + 1.0 + 0.0 + 0.5) / 6)


def test_is_is_the_dr_recursion_with_zero_control_variate():
    g = torch.Generator().manual_seed(5)
    r, rho, w = torch.randn(6, 7, generator=g), torch.rand(6, 7, generator=g), torch.rand(6, 7)
    boot = torch.randn(6, generator=g)
    dones = torch.rand(6, 7, generator=g) < 0.2
    zeros = torch.zeros(6, 7)
    ref = off_policy_values(r, rho, w, boot, 0.9, dones, zeros, zeros, clip=50.0)
    torch.testing.assert_close(is_values(r, rho, w, boot, 0.9, dones, clip=50.0), ref)
    torch.testing.assert_close(dr_values(r, zeros, zeros, rho, w, boot, 0.9, dones, clip=50.0), ref)
    with pytest.raises(ValueError, match="both"):
        off_policy_values(r, rho, w, boot, 0.9, dones, zeros, None)


def test_clip_keeps_long_products_finite():
    """ρπ·w_d = 20·2e4 per step over 40 steps overflows float32; `clip` bounds every step."""
    b, h = 3, 40
    ones = torch.ones(b, h)
    rho, w = 20.0 * ones, 2e4 * ones
    boot = torch.ones(b)
    raw = dr_values(ones, ones, ones, rho, w, boot, 0.99)
    assert not torch.isfinite(raw).all()
    out = dr_values(ones, ones, ones, rho, w, boot, 0.99, clip=1e6)
    assert torch.isfinite(out).all() and out.abs().max() <= 1e6
    # the clamp acts step by step, exactly like a clamped loop
    ref, nxt = [], 1.0
    for _ in range(h):
        nxt = min(max(1.0 + 20.0 * (1.0 + 0.99 * 2e4 * nxt - 1.0), -1e6), 1e6)
        ref.append(nxt)
    torch.testing.assert_close(out[0], torch.tensor(ref[::-1]))
    out_is = is_values(ones, rho, w, boot, 0.99, clip=10.0)
    assert out_is.abs().max() <= 10.0 and torch.isfinite(out_is).all()
    small = dr_values(ones, ones, ones, 0.5 * ones, 0.5 * ones, boot, 0.9, clip=1e6)
    torch.testing.assert_close(
        small, dr_values(ones, ones, ones, 0.5 * ones, 0.5 * ones, boot, 0.9)
    )
