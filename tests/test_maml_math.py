"""The maml base's mathematics against closed forms, finite differences and hand computations
(docs/design.md, "The MAML base"): the meta-gradient, first-order MAML, the outer
objectives, the baseline, GAE."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drat_cli.bases.maml import baseline as bl
from drat_cli.bases.maml.losses import (
    Samples,
    adapt,
    clipped_surrogate,
    inner_objective,
    mean_kl,
    surrogate,
)
from drat_cli.bases.maml.outer import TRPOOuter, conjugate_gradient
from drat_cli.bases.maml.policy import PolicySpec, distribution, log_prob


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# -- the meta-gradient on a bandit with a closed form -------------------------------------
# a ~ N(μ, σ²) with σ = e^s, reward r(a) = −(a − c)²: J(μ, s) = −((μ − c)² + e^{2s}),
# ∇J = (−2(μ − c), −2e^{2s}); θ' = θ + α∇J(θ), and the exact meta-gradient is
# d/dθ J(θ') = (−2(1 − 2α)²(μ − c), −2e^{2s'}(1 − 4α e^{2s})).
MU, S, C, ALPHA = 0.5, math.log(0.5), 0.0, 0.1
BANDIT = PolicySpec(obs_dim=1, action_dim=1, hidden=())  # θ = (w, b, s); obs = 0: mean = b


def exact_meta_gradient() -> tuple[float, float]:
    s_new = S - 2 * ALPHA * math.exp(2 * S)
    d_mu = -2 * (1 - 2 * ALPHA) ** 2 * (MU - C)
    d_s = -2 * math.exp(2 * s_new) * (1 - 4 * ALPHA * math.exp(2 * S))
    return d_mu, d_s


def bandit_samples(theta: torch.Tensor, n: int, gen: torch.Generator, baseline: float) -> Samples:
    """n actions per row of `theta` `[K, P]`, sampled from it; advantages r − baseline."""
    k = theta.shape[0]
    obs = torch.zeros(k, n, 1, dtype=torch.float64)
    with torch.no_grad():
        mean, log_std = distribution(BANDIT, theta, obs)
        action = mean + log_std.exp() * torch.randn(mean.shape, generator=gen, dtype=torch.float64)
        logp = log_prob(BANDIT, theta, obs, action)
    reward = -((action[..., 0] - C) ** 2)
    return Samples(obs, action, logp, reward - baseline, torch.ones(k, n, dtype=torch.float64))


def test_bandit_meta_gradient_matches_the_closed_form_within_3_standard_errors():
    gen = torch.Generator().manual_seed(0)
    k, n = 100, 500  # 100 meta-samples × (500 inner + 500 outer actions) = 10⁵ samples
    theta = torch.tensor([0.0, MU, S], dtype=torch.float64).repeat(k, 1).requires_grad_(True)
    j_pre = -((MU - C) ** 2 + math.exp(2 * S))  # constant baselines: no bias
    inner = bandit_samples(theta.detach(), n, gen, j_pre)
    (adapted,) = adapt(BANDIT, theta, [inner], ALPHA)
    mu_new, s_new = MU - 2 * ALPHA * (MU - C), S - 2 * ALPHA * math.exp(2 * S)
    outer = bandit_samples(adapted.detach(), n, gen, -((mu_new - C) ** 2 + math.exp(2 * s_new)))
    (grads,) = torch.autograd.grad(surrogate(BANDIT, adapted, outer).sum(), theta)
    est, se = grads.mean(0), grads.std(0) / math.sqrt(k)
    for i, exact in zip((1, 2), exact_meta_gradient(), strict=True):
        assert abs(float(est[i]) - exact) < 3 * float(se[i]), (
            i,
            float(est[i]),
            exact,
            float(se[i]),
        )
        assert float(se[i]) < 0.1 * abs(exact)  # the test has power: SE well below the value
    assert float(grads[:, 0].abs().max()) == 0.0  # w multiplies obs = 0
    # first-order MAML on the same samples misses (1 − 2α) in μ: far outside 3 SE
    (fo,) = torch.autograd.grad(
        surrogate(BANDIT, adapt(BANDIT, theta, [inner], ALPHA, True)[-1], outer).sum(), theta
    )
    assert abs(float(fo[:, 1].mean()) - exact_meta_gradient()[0]) > 3 * float(se[1])


def small_problem(dtype=torch.float64, k: int = 2, n: int = 7, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    spec = PolicySpec(obs_dim=2, action_dim=2, hidden=(3,))
    theta = (spec.init(gen) + 0.3 * torch.randn(spec.size, generator=gen)).to(dtype)

    def rows() -> Samples:
        obs = torch.randn(k, n, 2, generator=gen, dtype=dtype)
        act = torch.randn(k, n, 2, generator=gen, dtype=dtype)
        with torch.no_grad():
            logp = log_prob(spec, theta, obs, act) + 0.1 * torch.randn(
                k, n, generator=gen, dtype=dtype
            )
        adv = torch.randn(k, n, generator=gen, dtype=dtype)
        weight = torch.ones(k, n, dtype=dtype)
        weight[:, -1] = 0.0  # a padded row
        return Samples(obs, act, logp, adv, weight)

    return spec, theta, rows(), rows()


def meta_objective(spec, theta, inner, outer, first_order=False, alpha=0.1):
    return surrogate(spec, adapt(spec, theta, [inner], alpha, first_order)[-1], outer).sum()


def test_autograd_meta_gradient_equals_central_finite_differences():
    spec, theta, inner, outer = small_problem()
    theta = theta.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(meta_objective(spec, theta, inner, outer), theta)
    h = 1e-6
    fd = torch.zeros_like(grad)
    with torch.no_grad():
        for i in range(spec.size):
            e = torch.zeros_like(theta)
            e[i] = h
            fd[i] = (
                meta_objective(spec, theta + e, inner, outer)
                - meta_objective(spec, theta - e, inner, outer)
            ) / (2 * h)
    assert torch.allclose(grad, fd, atol=1e-6, rtol=0), float((grad - fd).abs().max())
    # two inner steps: also exact
    theta2 = theta.detach().clone().requires_grad_(True)

    def two(t):
        return surrogate(spec, adapt(spec, t, [inner, outer], 0.1)[-1], inner).sum()

    (grad2,) = torch.autograd.grad(two(theta2), theta2)
    with torch.no_grad():
        for i in range(0, spec.size, 5):
            e = torch.zeros_like(theta)
            e[i] = h
            fd_i = (two(theta2 + e) - two(theta2 - e)) / (2 * h)
            assert abs(float(grad2[i] - fd_i)) < 1e-6


def test_first_order_drops_exactly_the_hessian_term():
    spec, theta, inner, outer = small_problem()
    alpha = 0.1
    theta = theta.clone().requires_grad_(True)
    (full,) = torch.autograd.grad(meta_objective(spec, theta, inner, outer, False, alpha), theta)
    (first,) = torch.autograd.grad(meta_objective(spec, theta, inner, outer, True, alpha), theta)
    # d/dθ Σ_k F_k(θ + α∇J_k(θ)) = Σ_k (I + α H_k) g'_k, first order: Σ_k g'_k
    (adapted,) = adapt(spec, theta.detach(), [inner], alpha, first_order=True)
    hessian_term = torch.zeros_like(full)
    first_ref = torch.zeros_like(full)
    for k in range(len(inner)):
        one = Samples(
            *(getattr(inner, f)[k : k + 1] for f in ("obs", "action", "logp", "adv", "weight"))
        )
        hk = torch.autograd.functional.hessian(
            lambda t, one=one: inner_objective(spec, t, one).sum(), theta.detach()
        )
        pk = adapted[k].detach().requires_grad_(True)
        outer_k = Samples(
            *(getattr(outer, f)[k : k + 1] for f in ("obs", "action", "logp", "adv", "weight"))
        )
        (gk,) = torch.autograd.grad(surrogate(spec, pk[None], outer_k).sum(), pk)
        first_ref += gk
        hessian_term += alpha * hk @ gk
    assert torch.allclose(first, first_ref, atol=1e-12, rtol=0)
    assert torch.allclose(full - first, hessian_term, atol=1e-10, rtol=0)
    assert float(hessian_term.abs().max()) > 1e-3  # the term is not negligible here


# -- the outer objectives -----------------------------------------------------------------
def test_ppo_clipped_objective_against_a_hand_computation():
    spec = PolicySpec(obs_dim=1, action_dim=1, hidden=())
    theta = torch.zeros(spec.size, dtype=torch.float64)  # mean 0, σ = 1
    action = torch.tensor([[[0.3], [-1.0], [0.7], [2.0], [5.0]]], dtype=torch.float64)
    obs = torch.zeros(1, 5, 1, dtype=torch.float64)
    ratios = torch.tensor([[0.5, 1.0, 1.5, 2.0, 9.0]], dtype=torch.float64)
    logp = log_prob(spec, theta, obs, action) - ratios.log()  # so that π/μ = ratios
    adv = torch.tensor([[1.0, -1.0, 1.0, -1.0, 100.0]], dtype=torch.float64)
    weight = torch.tensor([[1.0, 1.0, 1.0, 1.0, 0.0]], dtype=torch.float64)  # last: padding
    s = Samples(obs, action, logp, adv, weight)
    # min(r A, clip(r, 0.8, 1.2) A): 0.5, −1, 1.2, −2 → mean −0.325
    got = clipped_surrogate(spec, theta, s, clip_eps=0.2)
    assert got.shape == (1,) and abs(float(got[0]) - (-0.325)) < 1e-12
    # the unclipped surrogate: (0.5 − 1 + 1.5 − 2) / 4
    assert abs(float(surrogate(spec, theta, s)[0]) - (-0.25)) < 1e-12


def test_trpo_step_satisfies_its_kl_constraint_and_improves_the_surrogate():
    spec, theta0, inner, outer = small_problem(k=3, n=20, seed=1)
    with torch.no_grad():  # post-update rows sampled by the adapted policy: μ = its density
        (old_post,) = adapt(spec, theta0, [inner], 0.1, first_order=True)
        outer.logp = log_prob(spec, old_post, outer.obs, outer.action)
    theta = torch.nn.Parameter(theta0.clone())
    trpo = TRPOOuter(
        spec,
        theta,
        max_kl=0.01,
        cg_iters=10,
        cg_damping=1e-5,
        backtrack_ratio=0.8,
        max_backtracks=15,
        inner_lr=0.1,
        first_order=False,
    )
    before = float(surrogate(spec, old_post, outer).mean().detach())
    out = trpo.step([inner], outer, [theta0, old_post])
    assert out["maml/trpo_accepted"] == 1.0
    (new_post,) = adapt(spec, theta.detach(), [inner], 0.1)
    kl = float(mean_kl(spec, old_post, new_post, outer).mean().detach())
    assert 0.0 < kl <= 0.01 + 1e-9 and abs(kl - out["maml/trpo_kl"]) < 1e-9
    assert float(surrogate(spec, new_post, outer).mean().detach()) > before


def test_conjugate_gradient_solves_a_linear_system():
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(6, 6, generator=gen, dtype=torch.float64)
    a = m @ m.T + 6 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(6, generator=gen, dtype=torch.float64)
    x = conjugate_gradient(lambda v: a @ v, b, iters=20)
    assert torch.allclose(x, torch.linalg.solve(a, b), atol=1e-8)


def test_batched_forward_equals_one_forward_per_task():
    gen = torch.Generator().manual_seed(0)
    spec = PolicySpec(obs_dim=3, action_dim=2, hidden=(8, 8))
    thetas = torch.stack(
        [spec.init(gen) + 0.1 * torch.randn(spec.size, generator=gen) for _ in range(4)]
    )
    obs = torch.randn(4, 5, 3, generator=gen)
    mean, log_std = distribution(spec, thetas, obs)
    for k in range(4):
        m_k, s_k = distribution(spec, thetas[k], obs[k])
        assert torch.allclose(mean[k], m_k, atol=1e-6) and torch.equal(log_std[k], s_k)


# -- the baseline and the advantages ------------------------------------------------------
def test_baseline_fit_equals_lstsq_of_the_ridge_system():
    rng = np.random.default_rng(0)
    k, n, d, T = 3, 40, 2, 10
    obs = torch.from_numpy(rng.normal(size=(k, n, d)) * 3)
    step = torch.from_numpy(rng.integers(0, T, size=(k, n)))
    feats = bl.features(obs, step, T).numpy()
    y = rng.normal(size=(k, n))
    mask = rng.random((k, n)) > 0.2
    reg = 1e-3
    coef = bl.fit(feats, y, mask, reg)
    for i in range(k):
        f = feats[i][mask[i]]
        big = np.concatenate([f, math.sqrt(reg) * np.eye(f.shape[1])])
        rhs = np.concatenate([y[i][mask[i]], np.zeros(f.shape[1])])
        ref = np.linalg.lstsq(big, rhs, rcond=None)[0]
        assert np.allclose(coef[i], ref, atol=1e-8, rtol=1e-8)
    # features: [o, o², τ, τ², τ³, 1], o clipped to ±10, τ = t / T
    o = torch.tensor([[12.0, -0.5]])
    f = bl.features(o, torch.tensor([5]), 10)[0]
    assert torch.allclose(f, torch.tensor([10.0, -0.5, 100.0, 0.25, 0.5, 0.25, 0.125, 1.0]))


def test_gae_with_lambda_one_is_discounted_return_minus_baseline():
    gen = torch.Generator().manual_seed(0)
    k, T, gamma = 5, 12, 0.9
    reward = torch.randn(k, T, generator=gen, dtype=torch.float64)
    value = torch.randn(k, T, generator=gen, dtype=torch.float64)
    lengths = torch.tensor([12, 1, 5, 11, 7])
    valid = torch.arange(T)[None, :] < lengths[:, None]
    ret = bl.discounted_returns(reward, valid, gamma)
    for i in range(k):  # the returns by hand
        n = int(lengths[i])
        for t in range(n):
            g = sum(gamma ** (u - t) * float(reward[i, u]) for u in range(t, n))
            assert abs(float(ret[i, t]) - g) < 1e-12
    adv = bl.gae(reward, value, valid, gamma, lam=1.0)
    assert torch.allclose(adv, torch.where(valid, ret - value, 0.0), atol=1e-12)
    # λ = 0: the one-step TD residuals
    v_next = torch.cat([value[:, 1:], torch.zeros(k, 1, dtype=value.dtype)], 1)
    v_next = torch.where(torch.arange(T)[None, :] + 1 < lengths[:, None], v_next, 0.0)
    td = torch.where(valid, reward + gamma * v_next - value, 0.0)
    assert torch.allclose(bl.gae(reward, value, valid, gamma, lam=0.0), td, atol=1e-12)


def test_normalised_advantages_have_zero_mean_unit_std_per_task():
    adv = torch.tensor([[1.0, 2.0, 3.0, 100.0], [0.0, 0.0, 4.0, 4.0]], dtype=torch.float64)
    mask = torch.tensor([[1, 1, 1, 0], [1, 1, 1, 1]], dtype=torch.bool)
    out, mean, std = bl.normalise(adv, mask)
    assert torch.allclose(mean, torch.tensor([2.0, 2.0], dtype=torch.float64))
    assert float(out[0, 3]) == 0.0
    for i in range(2):
        v = out[i][mask[i]]
        assert abs(float(v.mean())) < 1e-12 and abs(float(v.std(unbiased=False)) - 1) < 1e-6
