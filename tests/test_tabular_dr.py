"""Unbiasedness of the transfer DR estimator (Eq. 5) on a small tabular MDP pair.

Task i (the source) collects with behaviour μ under dynamics P_i; the target task j has
dynamics P_j, reward r_j and target policy π. For a window of H steps from s0, bootstrapped
with the true V_j(s_H), take expectations backwards: given s,

    E[V_DR(s)] = V̂(s) + E_μ[ρ̃(s,a) (r_j(s,a) − Q̂(s,a) + γ E_{P_i}[w(s,a,s') E V_DR(s')])].

- With the true policy ratio ρ̃ = π/μ the outer E_μ[ρ̃ ·] becomes E_π[·] and V̂ = E_π Q̂
  cancels Q̂: the estimator is unbiased for *any* Q̂ provided the dynamics weight is the
  true ratio w = P_j/P_i (then E_{P_i}[w V] = E_{P_j}[V]).
- With the exact Q_j (and V̂ = V_j) the bracket is zero in expectation for *any* policy
  weight ρ̃, again provided w = P_j/P_i, because r_j + γ E_{P_j} V_j = Q_j.
- There is no control variate at the state-transition level: a wrong w leaves
  γ (E_{P_i}[w V_j] − E_{P_j}[V_j]) uncancelled, so the estimator is biased even with the
  exact Q_j. The paper's "doubly robust" (policy weight or critic) thus covers the policy
  weight only; the dynamics weight has to be right for unbiasedness.

Each case checks the sample mean of V_DR(s0) (computed by `dr_values` on sampled
trajectories) against the exact expectation from the recursion above and against V_j(s0)
from a linear solve, with bounds from the sample's standard error.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drat_cli.targets import dr_values

S, A, H, GAMMA, N = 5, 3, 4, 0.9, 200_000


def make_pair(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    # mixing with uniform keeps P_i ≥ 0.5/S and μ ≥ 0.5/A, so the weights are bounded
    p_i = 0.5 / S + 0.5 * rng.dirichlet(np.ones(S), size=(S, A))
    p_j = rng.dirichlet(np.ones(S), size=(S, A))
    r_j = rng.uniform(0.0, 1.0, size=(S, A))
    mu = 0.5 / A + 0.5 * rng.dirichlet(np.ones(A), size=S)
    pi = rng.dirichlet(np.ones(A), size=S)
    p_pi = np.einsum("sa,sat->st", pi, p_j)
    v_j = np.linalg.solve(np.eye(S) - GAMMA * p_pi, np.sum(pi * r_j, axis=1))
    q_j = r_j + GAMMA * p_j @ v_j
    return dict(p_i=p_i, p_j=p_j, r_j=r_j, mu=mu, pi=pi, v_j=v_j, q_j=q_j)


def sample_windows(m: dict[str, np.ndarray], seed: int) -> tuple[np.ndarray, ...]:
    """N trajectories of H steps from s0 = 0 under μ and P_i, vectorised over trajectories."""
    rng = np.random.default_rng(seed)
    s = np.zeros(N, dtype=np.int64)
    states, actions, nexts = [], [], []
    for _ in range(H):
        a = (rng.random(N)[:, None] > np.cumsum(m["mu"][s], axis=1)).sum(axis=1)
        a = np.minimum(a, A - 1)
        s2 = (rng.random(N)[:, None] > np.cumsum(m["p_i"][s, a], axis=1)).sum(axis=1)
        s2 = np.minimum(s2, S - 1)
        states.append(s)
        actions.append(a)
        nexts.append(s2)
        s = s2
    return np.stack(states, 1), np.stack(actions, 1), np.stack(nexts, 1)


def exact_mean(m, q_hat, v_hat, rho, w) -> float:
    """E[V_DR(s0)] by the backward recursion of first moments (no sampling)."""
    mean = m["v_j"].copy()  # bootstrap at s_H
    for _ in range(H):
        inner = m["r_j"] - q_hat + GAMMA * np.einsum("sat,sat,t->sa", m["p_i"], w, mean)
        mean = v_hat + np.sum(m["mu"] * rho * inner, axis=1)
    return float(mean[0])


def sampled_dr(m, windows, q_hat, v_hat, rho, w) -> tuple[float, float]:
    s, a, s2 = windows
    t = torch.as_tensor
    out = dr_values(
        t(m["r_j"][s, a]),
        t(v_hat[s]),
        t(q_hat[s, a]),
        t(rho[s, a]),
        t(w[s, a, s2]),
        t(m["v_j"][s2[:, -1]]),
        GAMMA,
    )
    v0 = out[:, 0].numpy()
    return float(v0.mean()), float(v0.std(ddof=1) / np.sqrt(N))


@pytest.fixture(scope="module")
def setup():
    m = make_pair(7)
    return m, sample_windows(m, 11)


def _weights(m):
    true_rho = m["pi"] / m["mu"]
    true_w = m["p_j"] / m["p_i"]
    rng = np.random.default_rng(3)
    q_wrong = m["q_j"] + rng.normal(0.0, 1.0, size=(S, A))
    v_wrong = np.sum(m["pi"] * q_wrong, axis=1)
    rho_wrong = rng.uniform(0.2, 2.0, size=(S, A))
    return true_rho, true_w, q_wrong, v_wrong, rho_wrong


def _unbiased_cases(m):
    true_rho, true_w, q_wrong, v_wrong, rho_wrong = _weights(m)
    return {
        "wrong critic, true weights": (q_wrong, v_wrong, true_rho, true_w),
        "exact critic, wrong policy weight": (m["q_j"], m["v_j"], rho_wrong, true_w),
        "exact critic, no policy weight": (m["q_j"], m["v_j"], np.ones((S, A)), true_w),
    }


def _biased_cases(m):
    true_rho, true_w, q_wrong, v_wrong, rho_wrong = _weights(m)
    ones = np.ones((S, A, S))
    return {
        "exact critic, w_d = 1": (m["q_j"], m["v_j"], true_rho, ones),
        "exact critic, w_d = 0.5": (m["q_j"], m["v_j"], true_rho, 0.5 * ones),
        "wrong critic and wrong policy weight": (q_wrong, v_wrong, rho_wrong, true_w),
    }


@pytest.mark.parametrize(
    "case",
    [
        "wrong critic, true weights",
        "exact critic, wrong policy weight",
        "exact critic, no policy weight",
    ],
)
def test_unbiased(setup, case):
    m, windows = setup
    q_hat, v_hat, rho, w = _unbiased_cases(m)[case]
    truth = float(m["v_j"][0])
    assert exact_mean(m, q_hat, v_hat, rho, w) == pytest.approx(truth, abs=1e-10)
    mean, se = sampled_dr(m, windows, q_hat, v_hat, rho, w)
    assert 0 < se < 0.02 * abs(truth)  # the bound below is informative
    assert abs(mean - truth) < 4 * se, (case, mean, truth, se)


@pytest.mark.parametrize(
    "case",
    ["exact critic, w_d = 1", "exact critic, w_d = 0.5", "wrong critic and wrong policy weight"],
)
def test_biased(setup, case):
    m, windows = setup
    q_hat, v_hat, rho, w = _biased_cases(m)[case]
    truth = float(m["v_j"][0])
    expected = exact_mean(m, q_hat, v_hat, rho, w)
    mean, se = sampled_dr(m, windows, q_hat, v_hat, rho, w)
    assert abs(mean - expected) < 4 * se, (case, mean, expected, se)  # sampler and DP agree
    assert abs(mean - truth) > 6 * se, (case, mean, truth, se)
    assert abs(expected - truth) > 6 * se


def test_theory_check_moments_match_enumeration():
    """bench/theory_check.py's exact first/second-moment recursion equals brute-force
    enumeration of every trajectory of a 3-step window (DR and IS, arbitrary weights)."""
    import importlib.util
    import itertools
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "theory_check.py"
    spec = importlib.util.spec_from_file_location("theory_check", path)
    tc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tc)
    rng = np.random.default_rng(1)
    m = tc.draw_pair(rng, "sparse")
    q_hat, v_hat = tc.critic(m, 0.3, rng)
    w = rng.uniform(0.0, 2.0, size=(tc.S, tc.A, tc.S))
    h, s0 = 3, 2
    for qh, vh in ((q_hat, v_hat), (0 * q_hat, 0 * v_hat)):
        mean, sq = tc.moments(m, w, qh, vh, h, v_hat)
        e1 = e2 = 0.0
        for acts in itertools.product(range(tc.A), repeat=h):
            for states in itertools.product(range(tc.S), repeat=h):
                p, s, path_ = 1.0, s0, []
                for a, s2 in zip(acts, states, strict=True):
                    p *= m["mu"][s, a] * m["p_i"][s, a, s2]
                    path_.append((s, a, s2))
                    s = s2
                x = v_hat[s]
                for s, a, s2 in reversed(path_):
                    x = vh[s] + m["rho"][s, a] * (
                        m["r_j"][s, a] + tc.GAMMA * w[s, a, s2] * x - qh[s, a]
                    )
                e1, e2 = e1 + p * x, e2 + p * x * x
        assert mean[s0] == pytest.approx(e1, rel=1e-10)
        assert sq[s0] == pytest.approx(e2, rel=1e-10)
