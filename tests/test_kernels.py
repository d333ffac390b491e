"""DRaE's dynamics-weight kernels and the drae-mb target against direct computations."""

from __future__ import annotations

import math

import pytest
import torch

from drat_cli.targets.kernels import (
    between_task_log_weight,
    between_task_spread,
    masked_quantiles,
    model_based_targets,
    paper_log_weight,
    smoothed_ratio_log_weight,
)
from drat_cli.transfer.windows import windows_per_slot

D = 3


def hand_ensemble(seed: int = 0, k: int = 5, n: int = 7):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(k, n, D, generator=g, dtype=torch.float64)  # [tasks, rows, d]
    stds = 0.1 + torch.rand(k, n, D, generator=g, dtype=torch.float64)
    y = torch.randn(n, D, generator=g, dtype=torch.float64)
    return means, stds, y


def normal_logpdf(x: float, mu: float, sd: float) -> float:
    return -0.5 * ((x - mu) / sd) ** 2 - math.log(sd * math.sqrt(2 * math.pi))


def test_spread_is_population_std_over_tasks():
    means, _, _ = hand_ensemble()
    tau = between_task_spread(means)
    for r in range(means.shape[1]):
        for d in range(D):
            col = [float(means[k, r, d]) for k in range(means.shape[0])]
            m = sum(col) / len(col)
            assert float(tau[r, d]) == pytest.approx(
                math.sqrt(sum((c - m) ** 2 for c in col) / len(col)), rel=1e-12
            )
    assert torch.all(between_task_spread(means[:1]) == 0)


@pytest.mark.parametrize("mode", ["joint", "per_dim"])
def test_between_task_against_the_gaussian_ratio(mode):
    means, stds, y = hand_ensemble(1)
    j = 2
    tau = between_task_spread(means)
    got = between_task_log_weight(y, means[j], stds[j], tau, mode)
    for r in range(y.shape[0]):
        total = 0.0
        for d in range(D):
            s = math.sqrt(float(stds[j, r, d]) ** 2 + float(tau[r, d]) ** 2)
            yd = float(y[r, d])
            total += normal_logpdf(yd, float(means[j, r, d]), s) - normal_logpdf(yd, yd, s)
        expect = total / D if mode == "per_dim" else total
        assert float(got[r]) == pytest.approx(expect, rel=1e-10, abs=1e-12)


def test_between_task_in_unit_interval_one_at_the_mean_and_falls_with_distance():
    means, stds, _ = hand_ensemble(2)
    tau = between_task_spread(means)
    mu, sd = means[0], stds[0]
    assert torch.all(between_task_log_weight(mu, mu, sd, tau) == 0.0)  # w_d = 1 exactly
    direction = torch.ones_like(mu)
    s = torch.sqrt(sd**2 + tau**2)
    previous = torch.zeros(mu.shape[0], dtype=mu.dtype)
    for k in (0.5, 1.0, 2.0, 4.0):
        lw = between_task_log_weight(mu + k * s * direction, mu, sd, tau)
        assert torch.all(lw <= 0.0) and torch.all(lw < previous)
        # distance in units of s: k stds in each of D dims gives exactly −½ D k²
        assert torch.allclose(lw, torch.full_like(lw, -0.5 * D * k * k), rtol=1e-12)
        previous = lw
    w = torch.exp(between_task_log_weight(mu + 50 * s, mu, sd, tau))
    assert torch.all((w >= 0) & (w <= 1))


def test_between_task_wider_when_tasks_differ_more():
    means, stds, y = hand_ensemble(3)
    tau = between_task_spread(means)
    narrow = between_task_log_weight(y, means[0], stds[0], tau)
    wide = between_task_log_weight(y, means[0], stds[0], 3 * tau)
    assert torch.all(wide >= narrow)


@pytest.mark.parametrize("mode", ["joint", "per_dim"])
def test_smoothed_ratio_against_direct_computation(mode):
    means, stds, y = hand_ensemble(4)
    i, j = 0, 3
    tau = between_task_spread(means)
    got = smoothed_ratio_log_weight(y, means[j], stds[j], means[i], stds[i], tau, mode)
    for r in range(y.shape[0]):
        total = 0.0
        for d in range(D):
            t2 = float(tau[r, d]) ** 2
            sj = math.sqrt(float(stds[j, r, d]) ** 2 + t2)
            si = math.sqrt(float(stds[i, r, d]) ** 2 + t2)
            yd = float(y[r, d])
            total += normal_logpdf(yd, float(means[j, r, d]), sj) - normal_logpdf(
                yd, float(means[i, r, d]), si
            )
        expect = total / D if mode == "per_dim" else total
        assert float(got[r]) == pytest.approx(expect, rel=1e-10, abs=1e-12)
    # the same task on both sides is exactly 1, whatever y is
    same = smoothed_ratio_log_weight(y, means[j], stds[j], means[j], stds[j], tau)
    assert torch.all(same == 0.0)


def test_paper_kernel_is_the_literal_reference_gaussian():
    means, stds, y = hand_ensemble(5)
    sigma = float(stds.min())
    got = paper_log_weight(y, means[1], stds[1], sigma)
    for r in range(y.shape[0]):
        expect = sum(
            normal_logpdf(float(y[r, d]), float(means[1, r, d]), float(stds[1, r, d]))
            - normal_logpdf(0.0, 0.0, sigma)
            for d in range(D)
        )
        assert float(got[r]) == pytest.approx(expect, rel=1e-10)
    assert torch.all(got <= 1e-12)  # σ ≤ every predicted std: the ratio is at most 1


def test_bad_mode_is_an_error():
    means, stds, y = hand_ensemble()
    with pytest.raises(ValueError, match="log_ratio must be one of"):
        between_task_log_weight(y, means[0], stds[0], stds[0], "sum")


def test_quantiles_ignore_padding_garbage():
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])
    valid = torch.tensor([[True, True, False, False], [True, True, True, False]])
    base = masked_quantiles(x, valid)
    garbage = torch.where(valid, x, torch.tensor(float("nan")))
    garbage[0, 3] = 1e30
    assert masked_quantiles(garbage, valid) == base
    ref = torch.quantile(torch.tensor([1.0, 2.0, 5.0, 6.0, 7.0], dtype=torch.float64), 0.5)
    assert base[0.5] == pytest.approx(float(ref))
    assert all(math.isnan(v) for v in masked_quantiles(x, torch.zeros_like(valid)).values())


@pytest.mark.parametrize("budget,horizon", [(64, 20), (64, 1), (60, 20), (5, 20), (0, 7)])
def test_every_horizon_gets_the_same_row_budget(budget, horizon):
    lengths = windows_per_slot(budget, horizon)
    assert sum(lengths) == budget
    assert len(lengths) == math.ceil(budget / horizon)
    assert all(1 <= n <= horizon for n in lengths)


def test_model_based_target_formula_and_its_limits():
    g = torch.Generator().manual_seed(7)
    shape = (4, 5)
    r, v_dr, v_bar, v_bar_model = (torch.randn(shape, generator=g) for _ in range(4))
    w = torch.rand(shape, generator=g)
    done = torch.zeros(shape, dtype=torch.bool)
    done[1, 2] = True
    gamma = 0.9
    y = model_based_targets(r, w, v_dr, v_bar, v_bar_model, gamma, done)
    for b in range(shape[0]):
        for t in range(shape[1]):
            if done[b, t]:
                expect = float(r[b, t])
            else:
                expect = float(r[b, t]) + gamma * (
                    float(v_bar_model[b, t]) + float(w[b, t]) * (float(v_dr[b, t] - v_bar[b, t]))
                )
            assert float(y[b, t]) == pytest.approx(expect, rel=1e-6, abs=1e-6)
    # w_d = 1 and the model predicting s' exactly (V̄(ŝ') = V̄(s')): the drae target r + γ V_DR
    ones = torch.ones(shape)
    same = model_based_targets(r, ones, v_dr, v_bar, v_bar, gamma, done)
    drae = torch.where(done, r, r + gamma * ones * v_dr)
    assert torch.allclose(same, drae, atol=1e-6)
    # w_d = 0: a one-step model-based target
    zero = model_based_targets(r, torch.zeros(shape), v_dr, v_bar, v_bar_model, gamma, done)
    assert torch.allclose(zero, torch.where(done, r, r + gamma * v_bar_model))
