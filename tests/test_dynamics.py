"""DynamicsEnsemble: learns per-task linear dynamics, batched == per-member, checkpoints."""

from __future__ import annotations

import io
import math

import pytest
import torch
from torch.nn import functional as F

from drat_cli.dynamics import DynamicsEnsemble

K, D, U = 3, 3, 2  # tasks, state dim, action dim
HIDDEN = (32, 32)


def linear_tasks(n: int, seed: int, noise: float = 0.05):
    """s' = s + s A_k + a B_k + noise, with different A_k, B_k per task."""
    g = torch.Generator().manual_seed(seed)
    mats = torch.Generator().manual_seed(99)  # the same tasks for every call
    a_mat = torch.randn(K, D, D, generator=mats) * 0.4
    b_mat = torch.randn(K, U, D, generator=mats) * 0.8
    obs = torch.randn(K, n, D, generator=g)
    act = torch.rand(K, n, U, generator=g) * 2 - 1
    nxt = obs + obs @ a_mat + act @ b_mat + noise * torch.randn(K, n, D, generator=g)
    return obs, act, nxt


def make(seed: int = 0, **kw) -> DynamicsEnsemble:
    return DynamicsEnsemble(
        K, D, U, hidden=HIDDEN, generator=torch.Generator().manual_seed(seed), **kw
    )


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny matmuls: one thread is faster and immune to a busy second core."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def trained(one_thread):
    train, test = linear_tasks(512, seed=1), linear_tasks(256, seed=2)
    ens = make()
    ens.update_normalizer(*train)
    before = ens.heldout_nll(*test)
    ens.fit(*train, steps=400, batch_size=128, generator=torch.Generator().manual_seed(3))
    return ens, train, test, before


def test_each_member_learns(trained):
    ens, _, test, before = trained
    after = ens.heldout_nll(*test)
    assert after.shape == (K,)
    assert torch.all(after < before - 3.0), (before, after)
    assert torch.all(after < 0.0)  # noise 0.05 in normalised units: the NLL can go negative


def test_members_fit_their_own_task(trained):
    ens, _, test, _ = trained
    obs, act, nxt = test
    # member k's error on task k's data is far below its error on the other tasks' data
    for k in range(K):
        errs = []
        for j in range(K):
            pred = ens.predict_next_obs(torch.full((obs.shape[1],), k), obs[j], act[j])
            errs.append(float(((pred.detach() - nxt[j]) ** 2).mean()))
        others = [e for j, e in enumerate(errs) if j != k]
        assert errs[k] < 0.1 * min(others), (k, errs)
    mean0, _ = ens.predict(torch.zeros(16, dtype=torch.long), obs[0, :16], act[0, :16])
    mean1, _ = ens.predict(torch.ones(16, dtype=torch.long), obs[0, :16], act[0, :16])
    assert (mean0 - mean1).abs().mean() > 0.1


def reference_member(ens: DynamicsEnsemble, k: int, obs, act, nxt):
    """Member k as a plain MLP built from its slice of the stacked weights."""
    x = (torch.cat([obs, act], -1) - ens.in_mean) / ens.in_std
    h = x
    n_layers = len(ens.weights)
    for i in range(n_layers):
        h = F.linear(h, ens.weights[i][k].T, ens.biases[i][k, 0])
        if i < n_layers - 1:
            h = F.silu(h)
    mean, raw = h[..., :D], h[..., D:]
    hi, lo = ens.max_logstd, ens.min_logstd
    logstd = (lo + F.softplus(hi - F.softplus(hi - raw) - lo)).clamp(lo, hi)
    y = (nxt - obs - ens.out_mean) / ens.out_std
    return torch.distributions.Normal(mean, logstd.exp()).log_prob(y).sum(-1), mean


def test_batched_equals_member_loop():
    ens = make(seed=5)
    obs, act, nxt = linear_tasks(64, seed=4)
    ens.update_normalizer(obs, act, nxt)  # non-trivial statistics
    g = torch.Generator().manual_seed(0)
    tid = torch.randint(0, K, (40,), generator=g)
    idx = torch.randint(0, 64, (40,), generator=g)
    o, a, n = obs[tid, idx], act[tid, idx], nxt[tid, idx]
    with torch.no_grad():
        lp = ens.log_prob(tid, o, a, n)
        mean, _ = ens.predict(tid, o, a)
        for r in range(40):
            ref_lp, ref_mean = reference_member(ens, int(tid[r]), o[r], a[r], n[r])
            torch.testing.assert_close(lp[r], ref_lp, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(mean[r], ref_mean, rtol=1e-5, atol=1e-5)
    # per_dim sums to the joint; [B, T, d] inputs give [B, T]
    pd = ens.log_prob(tid, o, a, n, per_dim=True)
    torch.testing.assert_close(pd.sum(-1), lp)
    lp_bt = ens.log_prob(tid[:4], obs[tid[:4], :5], act[tid[:4], :5], nxt[tid[:4], :5])
    assert lp_bt.shape == (4, 5)
    torch.testing.assert_close(
        lp_bt[2, 3], ens.log_prob(tid[2:3], obs[tid[2], 3:4], act[tid[2], 3:4], nxt[tid[2], 3:4])[0]
    )


def test_shared_variant_learns():
    train, test = linear_tasks(512, seed=1), linear_tasks(256, seed=2)
    ens = make(shared=True)
    assert ens.weights[0].shape[0] == 1  # one network, conditioned on a task embedding
    ens.update_normalizer(*train)
    before = ens.heldout_nll(*test)
    ens.fit(*train, steps=400, batch_size=128, generator=torch.Generator().manual_seed(3))
    after = ens.heldout_nll(*test)
    assert torch.all(after < before - 2.0), (before, after)


def test_state_dict_round_trip(trained):
    ens, _, test, _ = trained
    obs, act, nxt = test
    tid = torch.arange(K)[:, None].expand(K, 8)
    lp = ens.log_prob(tid, obs[:, :8], act[:, :8], nxt[:, :8])
    state = ens.state_dict()
    assert {"in_mean", "in_std", "out_mean", "out_std"} <= set(state)
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    other = make(seed=123)
    other.load_state_dict(torch.load(buf, weights_only=True))
    torch.testing.assert_close(
        other.log_prob(tid, obs[:, :8], act[:, :8], nxt[:, :8]), lp, rtol=0, atol=0
    )


def test_deterministic_given_generators():
    train = linear_tasks(128, seed=1)
    outs = []
    for _ in range(2):
        ens = make(seed=8)
        ens.fit(*train, steps=20, batch_size=32, generator=torch.Generator().manual_seed(9))
        outs.append(torch.cat([p.detach().flatten() for p in ens.parameters()]))
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)


def test_ragged_lists_and_empty_task():
    obs, act, nxt = linear_tasks(64, seed=1)
    lists = [[obs[0], obs[1][:10], obs[2][:0]], [act[0], act[1][:10], act[2][:0]]]
    lists.append([nxt[0], nxt[1][:10], nxt[2][:0]])
    ens = make(seed=2)
    before = [w[2].detach().clone() for w in ens.weights]
    ens.fit(*lists, steps=10, batch_size=16, generator=torch.Generator().manual_seed(0))
    for w, w0 in zip(ens.weights, before, strict=True):
        torch.testing.assert_close(w[2], w0, rtol=0, atol=0)  # no data: untouched
    nll = ens.heldout_nll(*lists)
    assert torch.isfinite(nll[:2]).all() and math.isnan(float(nll[2]))


def test_std_bounds_and_min_std():
    ens = make(seed=1, min_logstd=-4.0, max_logstd=0.5)
    obs = torch.randn(50, D) * 1e3  # extreme inputs drive the raw log-std far out
    act = torch.randn(50, U) * 1e3
    tid = torch.arange(50) % K
    _, std = ens.predict(tid, obs, act)
    assert (std >= math.exp(-4.0)).all() and (std <= math.exp(0.5)).all()
    assert float(std.min()) < math.exp(-3.9) and float(std.max()) > math.exp(0.4)  # reached
    smin = ens.min_std(tid, obs, act)
    assert smin == pytest.approx(float(std.min()))
    assert ens.min_std() == pytest.approx(math.exp(-4.0))
    assert torch.isfinite(ens.log_prob(tid, obs, act, obs + 1e4)).all()
