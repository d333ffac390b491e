"""`drae`'s `target.kernel` and `target.rho_l` against direct computations (docs/design.md,
"The estimators")."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from conftest import progress_numbers

from drat_cli.api import TransferMode
from drat_cli.targets.drae import DRAEConfig, DRAETarget
from drat_cli.targets.estimators import drae_weights, log_ratio_to_weight, rho_l_update
from drat_cli.targets.kernels import (
    between_task_log_weight,
    between_task_spread,
    masked_quantiles,
    paper_log_weight,
    smoothed_ratio_log_weight,
)
from drat_cli.transfer.component import SampleTransfer
from drat_cli.transfer.dynamics import DynamicsEnsemble

K, D, A, M, T = 4, 3, 2, 5, 6
QKEYS = ("w_d_q05", "w_d_q25", "w_d_q50", "w_d_q75", "w_d_q95")


def ensemble() -> DynamicsEnsemble:
    g = torch.Generator().manual_seed(0)
    dyn = DynamicsEnsemble(K, D, A, hidden=(16,), generator=g)
    with torch.no_grad():
        dyn.in_mean.copy_(torch.randn(D + A, generator=g) * 0.1)
        dyn.in_std.copy_(0.5 + torch.rand(D + A, generator=g))
        dyn.out_mean.copy_(torch.randn(D, generator=g) * 0.1)
        dyn.out_std.copy_(0.2 + torch.rand(D, generator=g))
    return dyn


def transfer_set(seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(M, T, D, generator=g)
    act = torch.randn(M, T, A, generator=g)
    next_obs = obs + 0.3 * torch.randn(M, T, D, generator=g)
    src = torch.tensor([0, 1, 2, 3, 0])
    tgt = torch.tensor([1, 2, 3, 0, 2])
    valid = torch.ones(M, T, dtype=torch.bool)
    valid[1, 4:] = False  # two trajectories end early
    valid[3, 2:] = False
    return src, tgt, obs, act, next_obs, valid


def target(**kw) -> DRAETarget:
    return DRAETarget(replace(DRAEConfig(), **kw))


def direct(dyn, src, tgt, obs, act, next_obs, kernel, mode):
    """Per trajectory and per task through `predict`, then the kernel functions."""
    out = torch.empty(M, T)
    for m in range(M):
        preds = [dyn.predict(torch.tensor([k]), obs[m], act[m]) for k in range(K)]
        means = torch.stack([p[0] for p in preds])
        stds = torch.stack([p[1] for p in preds])
        y = (next_obs[m] - obs[m] - dyn.out_mean) / dyn.out_std
        tau = between_task_spread(means)
        j, i = int(tgt[m]), int(src[m])
        if kernel == "between-task":
            out[m] = between_task_log_weight(y, means[j], stds[j], tau, mode)
        else:
            out[m] = smoothed_ratio_log_weight(y, means[j], stds[j], means[i], stds[i], tau, mode)
    return out


@pytest.mark.parametrize("mode", ["joint", "per_dim"])
@pytest.mark.parametrize("kernel", ["between-task", "smoothed-ratio"])
def test_kernels_match_direct_computation(kernel, mode):
    dyn = ensemble()
    src, tgt, obs, act, nxt, valid = transfer_set()
    t = target(kernel=kernel, log_ratio=mode, rho_max=1.0)
    assert t.needs_dynamics
    rho_l = 0.05
    w, diag = t.dynamics_weights(src, tgt, obs, act, nxt, dyn, rho_l, valid=valid)
    log_w = direct(dyn, src, tgt, obs, act, nxt, kernel, mode)
    want = log_ratio_to_weight(log_w, rho_l, 1.0)
    torch.testing.assert_close(w[valid], want[valid], rtol=1e-4, atol=1e-6)
    if kernel == "between-task":
        assert bool(((w > 0) & (w <= 1)).all())
    qs = masked_quantiles(w, valid)
    for key, q in zip(QKEYS, qs.values(), strict=True):
        assert diag[key] == pytest.approx(q)
    assert math.isfinite(diag["tau_mean"]) and diag["tau_mean"] > 0


def test_predict_all_tasks_matches_predict_and_chunks():
    dyn = ensemble()
    _, _, obs, act, nxt, _ = transfer_set()
    means, stds = dyn.predict_all_tasks(obs, act)
    small = dyn.predict_all_tasks(obs, act, max_elements=K * 16 * 3)  # 3 rows per chunk
    assert means.shape == stds.shape == (K, M, T, D)
    for k in range(K):
        mk, sk = dyn.predict(torch.tensor([k]), obs.reshape(-1, D), act.reshape(-1, A))
        torch.testing.assert_close(means[k].reshape(-1, D), mk, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(stds[k].reshape(-1, D), sk, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(small[0], means, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(small[1], stds, rtol=1e-5, atol=1e-6)
    y = dyn.normalised_delta(obs, nxt)
    torch.testing.assert_close(y, (nxt - obs - dyn.out_mean) / dyn.out_std)


def test_kernel_one_needs_no_dynamics():
    src, tgt, obs, act, nxt, valid = transfer_set()
    t = target(kernel="one")
    assert not t.needs_dynamics
    w, diag = t.dynamics_weights(src, tgt, obs, act, nxt, None, 0.3, valid=valid)
    assert bool((w == 1).all())
    assert all(diag[k] == 1.0 for k in QKEYS)


@pytest.mark.parametrize("mode", ["joint", "per_dim"])
def test_default_paper_reproduces_todays_weights(mode):
    dyn = ensemble()
    src, tgt, obs, act, nxt, valid = transfer_set()
    t = DRAETarget(replace(DRAEConfig(), log_ratio=mode))
    assert t.kernel == "paper" and t.rho_l_mode == "clipped_mean" and t.updates_rho_l
    rho_l = 0.2
    w, diag = t.dynamics_weights(src, tgt, obs, act, nxt, dyn, rho_l)
    sigma = dyn.min_std(tgt, obs, act)
    lp_j = dyn.log_prob(tgt, obs, act, nxt)
    assert torch.equal(w, drae_weights(lp_j, sigma, D, rho_l, 1.0, mode))
    assert diag["sigma"] == sigma
    # the kernel module's reading of Alg. 1 line 10 is the same weight
    mean_j, std_j = dyn.predict(tgt, obs, act)
    y = dyn.normalised_delta(obs, nxt)
    via_kernel = log_ratio_to_weight(paper_log_weight(y, mean_j, std_j, sigma, mode), rho_l, 1.0)
    torch.testing.assert_close(w, via_kernel, rtol=1e-4, atol=1e-6)


def garbage(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    bad = torch.full_like(x, 1e30)
    bad[..., 0] = math.nan
    return torch.where(valid[..., None], x, bad)


@pytest.mark.parametrize(
    "kw",
    [
        {"kernel": "between-task"},
        {"kernel": "smoothed-ratio", "log_ratio": "per_dim"},
        {"kernel": "one"},
        {"kernel": "paper", "sigma": 0.05},  # σ from p_ψ: tests/test_budget.py
    ],
)
def test_padding_garbage_changes_no_valid_weight_nor_diagnostic(kw):
    dyn = ensemble()
    src, tgt, obs, act, nxt, valid = transfer_set()
    zeros = [torch.where(valid[..., None], x, 0.0) for x in (obs, act, nxt)]
    junk = [garbage(x, valid) for x in (obs, act, nxt)]
    t = target(**kw)
    w0, d0 = t.dynamics_weights(src, tgt, *zeros, dyn, 0.1, valid=valid)
    w1, d1 = t.dynamics_weights(src, tgt, *junk, dyn, 0.1, valid=valid)
    assert torch.equal(w0[valid], w1[valid])
    assert bool(torch.isfinite(w1).all())
    new = [*QKEYS, "tau_mean"] if kw["kernel"] != "paper" else list(QKEYS)
    if kw["kernel"] in ("between-task", "smoothed-ratio"):
        new += ["w_d_frac_clipped_low", "w_d_frac_clipped_high", "log_ratio_mean"]
    for key in new:
        if key in d0:
            assert d0[key] == d1[key], key
    # and the quantiles are those of the valid weights alone
    qs = masked_quantiles(w0, valid)
    assert [d0[k] for k in QKEYS] == list(qs.values())


def test_rho_l_update_modes_on_hand_values():
    rv = [torch.tensor([-0.5, 0.25, 1.5, 9.0]), torch.tensor([0.5, 2.0])]
    keep = [torch.tensor([True, True, True, False]), torch.tensor([True, False])]
    assert rho_l_update(rv, keep) == pytest.approx((0.0 + 0.25 + 1.0 + 0.5) / 4)
    assert rho_l_update(rv, keep, clip=False) == pytest.approx((-0.5 + 0.25 + 1.5 + 0.5) / 4)


class _Stub:
    """What `SampleTransfer.end_iteration` reads of the target."""

    needs_critic = True

    def __init__(self, mode: str) -> None:
        t = target(rho_l=mode)
        self.updates_rho_l, self.rho_l_mode = t.updates_rho_l, t.rho_l_mode


@pytest.mark.parametrize(
    ("mode", "want"),
    [("clipped_mean", (0.0 + 1.0 + 1.0) / 3), ("mean", (-1.0 + 2.0 + 5.0) / 3), ("zero", 0.0)],
)
def test_component_moves_rho_l_by_mode(mode, want):
    st = SampleTransfer.__new__(SampleTransfer)
    st.target = _Stub(mode)  # type: ignore[assignment]
    st.transfer_set = None
    st.mode = TransferMode.TRANSFER
    st.rho_l, st._diag_sums, st._diag_count = 0.0, {}, 0
    st._rho_var = [torch.tensor([-1.0, 2.0, 5.0])]
    st._rho_kept = [torch.tensor([True, True, True])]
    out = st.end_iteration(None, None)  # type: ignore[arg-type]
    assert st.rho_l == pytest.approx(want)
    assert out["target/rho_l"] == pytest.approx(want)
    assert out["target/rho_var_mean"] == pytest.approx(2.0 / 3)  # the clipped mean, as today


def test_unclipped_rho_l_is_clamped_where_it_clips():
    dyn = ensemble()
    src, tgt, obs, act, nxt, valid = transfer_set()
    for kernel in ("paper", "between-task"):
        t = target(kernel=kernel, rho_l="mean")
        w_hi, _ = t.dynamics_weights(src, tgt, obs, act, nxt, dyn, 1.7, valid=valid)
        assert bool((w_hi == 1.0).all())  # ρ_l clamped to 1 = ρ_max
        w_neg, _ = t.dynamics_weights(src, tgt, obs, act, nxt, dyn, -0.4, valid=valid)
        w_zero, _ = t.dynamics_weights(src, tgt, obs, act, nxt, dyn, 0.0, valid=valid)
        assert torch.equal(w_neg, w_zero)


def test_bad_keys_are_refused():
    with pytest.raises(ValueError, match="kernel"):
        target(kernel="gauss")
    with pytest.raises(ValueError, match="rho_l"):
        target(rho_l="median")


def test_smoke_run_between_task_logs_finite_w_d_columns(cli, tmp_path):
    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        "point-robot-goal-params-sparse",
        "--method",
        "drat",
        "--preset",
        "smoke",
        "--run-dir",
        run,
        "--quiet",
        "target.kernel=between-task",
    )
    rows = progress_numbers(run)
    assert rows
    seen = False
    for row in rows:
        for key in (*QKEYS, "tau_mean", "w_d_mean"):
            value = row.get(f"target/{key}", "")
            if value != "":
                seen = True
                assert math.isfinite(float(value)), (key, value)
    assert seen
    last = rows[-1]
    assert all(last.get(f"target/{k}", "") != "" for k in (*QKEYS, "tau_mean"))


def test_model_next_obs_is_each_rows_target_task_prediction_and_padding_keeps_s_prime():
    """drae-mb's ŝ'_j: p_ψ^j's mean next state per transferred step, one batched call."""
    from types import SimpleNamespace

    dyn = ensemble()
    src, tgt, obs, act, nxt, valid = transfer_set()
    st = SampleTransfer.__new__(SampleTransfer)
    st.dynamics = dyn
    data = {"obs": obs, "action": act, "next_obs": nxt, "valid": valid}
    got = st.model_next_obs(SimpleNamespace(data=data, target_task=tgt))  # type: ignore[arg-type]
    for m in range(M):
        want = dyn.predict_next_obs(torch.tensor([int(tgt[m])]), obs[m], act[m])
        for t in range(T):
            if valid[m, t]:
                assert torch.allclose(got[m, t], want[t], atol=1e-6)
            else:
                assert torch.equal(got[m, t], nxt[m, t])


@pytest.mark.parametrize(
    "name, overrides",
    [
        ("dr", {}),
        ("is", {"dynamics_weight": "drae"}),
        ("is", {"dynamics_weight": "direct"}),
        ("is", {"dynamics_weight": "none"}),
        ("drae", {"kernel": "paper"}),
        ("drae", {"kernel": "between-task"}),
        ("drae", {"kernel": "between-task", "bandwidth": "model_rmse"}),
        ("drae", {"kernel": "smoothed-ratio"}),
        ("drae", {"kernel": "one"}),
        ("drae", {"kernel": "classifier"}),
        ("drae-mb", {}),
        ("dr2", {}),
        ("td", {}),
    ],
)
def test_every_weight_diagnostic_a_built_in_reports_is_in_its_metrics(name, overrides):
    """What `dynamics_weights` returns is declared in the target's own `metrics` (the
    transfer component warns about any other key)."""
    from drat_cli import discovery
    from drat_cli.targets.classifier import TransitionClassifier

    cls = discovery.load("targets", name)
    t = cls(replace(cls.Config(), **overrides))
    dyn = ensemble()
    dyn.heldout_rmse = torch.ones(K, D)
    src, tgt, obs, act, nxt, valid = transfer_set()
    clf = TransitionClassifier(K, D, A, hidden=(8,), noise=0.1)
    g = torch.Generator().manual_seed(0)
    flat = [x.reshape(-1, x.shape[-1]) for x in (obs, act, nxt)]
    clf.fit(*([x] * K for x in flat), g, steps=2)
    dyn.classifier = clf
    _, diag = t.dynamics_weights(src, tgt, obs, act, nxt, dyn, 0.2, valid=valid)
    assert set(diag) <= set(t.metrics), set(diag) - set(t.metrics)
