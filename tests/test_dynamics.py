"""DynamicsEnsemble: learns per-task linear dynamics, batched == per-member, checkpoints,
early stopping on held-out data."""

from __future__ import annotations

import io
import math

import pytest
import torch
from torch.nn import functional as F

from drat_cli.transfer.dynamics import DynamicsEnsemble

K, D, U = 3, 3, 2  # tasks, state dim, action dim
HIDDEN = (32, 32)


def linear_tasks(n: int, seed: int, noise: float = 0.05, scale: float = 1.0):
    """s' = s + s A_k + a B_k + noise, with different A_k, B_k per task; s ~ N(scale / 2,
    scale²) (scale 1: N(0, 1), the training distribution; larger: a shifted held-out one)."""
    g = torch.Generator().manual_seed(seed)
    mats = torch.Generator().manual_seed(99)  # the same tasks for every call
    a_mat = torch.randn(K, D, D, generator=mats) * 0.4
    b_mat = torch.randn(K, U, D, generator=mats) * 0.8
    obs = torch.randn(K, n, D, generator=g)
    if scale != 1.0:
        obs = obs * scale + scale / 2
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


# ------------------------------------------------------------------ early stopping
def overfit_data():
    """16 training transitions per task, held-out data from a shifted input distribution:
    the held-out NLL falls, then climbs far above its minimum (each member at its own step)."""
    return linear_tasks(16, seed=1), linear_tasks(64, seed=2, scale=2.0)


def flat(ens: DynamicsEnsemble) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in ens.parameters()])


def old_fit(ens: DynamicsEnsemble, obs, act, nxt, steps, batch_size, generator):
    """DynamicsEnsemble.fit before early stopping (c2015f1), verbatim but for the names."""
    ens.update_normalizer(obs, act, nxt)
    o, a, n, counts = ens._stack(obs, act, nxt)
    members = torch.nonzero(counts > 0).flatten()
    x_all = ens._inputs(o[members], a[members])
    y_all = ens._delta(o[members], n[members])
    n_k = counts[members].to(x_all.dtype)
    rows = torch.arange(members.numel(), device=o.device)[:, None]
    with torch.enable_grad():
        for _ in range(steps):
            u = torch.rand(members.numel(), batch_size, generator=generator)
            idx = (u.to(o.device) * n_k[:, None]).long().clamp(max=o.shape[1] - 1)
            mean, logstd = ens._net(x_all[rows, idx], members)
            nll = (
                (
                    (0.5 * ((y_all[rows, idx] - mean) * torch.exp(-logstd)) ** 2 + logstd)
                    + 0.5 * math.log(2.0 * math.pi)
                )
                .sum(-1)
                .mean(-1)
            )
            ens.optimizer.zero_grad(set_to_none=True)
            nll.sum().backward()
            ens.optimizer.step()


def reference_trajectory(shared: bool, steps: int, every: int):
    """Fixed-step training in chunks of `every` steps (the same draws as one fit): the
    held-out NLL per task and the parameters at every evaluation point, step 0 included."""
    train, held = overfit_data()
    ens = make(seed=4, shared=shared)
    ens.update_normalizer(*train)
    g = torch.Generator().manual_seed(5)
    points, nlls, params = [0], [ens.heldout_nll(*held)], [flat(ens)]
    while points[-1] < steps:
        chunk = min(every, steps - points[-1])
        ens.fit(*train, steps=chunk, batch_size=16, generator=g, update_normalizer=False)
        points.append(points[-1] + chunk)
        nlls.append(ens.heldout_nll(*held))
        params.append(flat(ens))
    return points, torch.stack(nlls), params, ens


@pytest.mark.parametrize("shared", [False, True], ids=["members", "shared"])
def test_early_stopping_restores_each_members_best_heldout(shared):
    steps, every, patience = 300, 10, 3
    points, nlls, params, fixed = reference_trajectory(shared, steps, every)
    judged = nlls.mean(1, keepdim=True) if shared else nlls  # [evaluations, members]
    # the stopping rule replayed on the reference: best so far per member, stop after
    # `patience` evaluations in a row in which no member improved
    best = torch.full((judged.shape[1],), math.inf)
    best_at = torch.zeros(judged.shape[1], dtype=torch.long)
    since, stop = 0, len(points) - 1
    for e in range(len(points)):
        better = judged[e] < best
        best = torch.where(better, judged[e], best)
        best_at = torch.where(better, e, best_at)
        since = 0 if bool(better.any()) else since + 1
        if since >= patience:
            stop = e
            break
    assert points[stop] < steps  # overfitting is certain: it does stop early
    assert len(set(best_at.tolist())) > 1 or shared  # the members' best steps differ

    train, held = overfit_data()
    ens = make(seed=4, shared=shared)
    out = ens.fit(
        *train,
        steps=steps,
        batch_size=16,
        generator=torch.Generator().manual_seed(5),
        heldout=held,
        eval_every=every,
        patience=patience,
    )
    assert out["dynamics/steps"] == points[stop]
    after = ens.heldout_nll(*held)  # recomputed after the restore: exactly the best seen
    expect = nlls[best_at, :] if shared else nlls[best_at, torch.arange(K)]
    torch.testing.assert_close(after, expect.reshape(-1), rtol=0, atol=0)
    if shared:
        torch.testing.assert_close(after.mean(), best[0], rtol=0, atol=0)
    else:
        # member k's stacked slices are the reference's at its best step
        ref = make(seed=4)
        for k in range(K):
            torch.nn.utils.vector_to_parameters(params[int(best_at[k])], ref.parameters())
            for w, w_ref in zip(ens.weights, ref.weights, strict=True):
                torch.testing.assert_close(w[k], w_ref[k], rtol=0, atol=0)
    fixed_nll = fixed.heldout_nll(*held)
    if shared:
        assert float(after.mean()) <= float(fixed_nll.mean())
    else:
        assert torch.all(after <= fixed_nll), (after, fixed_nll)
    assert float(fixed_nll.mean()) > float(after.mean()) + 10.0  # the fixed fit overfits
    rolled_back = (torch.tensor([points[i] for i in best_at.tolist()]) < points[stop]).float()
    assert out["dynamics/frac_members_stopped_early"] == pytest.approx(float(rolled_back.mean()))


def test_patience_zero_is_the_fixed_step_fit():
    """patience 0 (or no held-out data) trains exactly as fit did before early stopping."""
    train, held = overfit_data()
    ref = make(seed=4)
    g_ref = torch.Generator().manual_seed(5)
    old_fit(ref, *train, steps=120, batch_size=16, generator=g_ref)
    for kw in ({"heldout": held, "patience": 0}, {}):
        ens = make(seed=4)
        g = torch.Generator().manual_seed(5)
        out = ens.fit(*train, steps=120, batch_size=16, generator=g, **kw)
        torch.testing.assert_close(flat(ens), flat(ref), rtol=0, atol=0)
        assert torch.equal(g.get_state(), g_ref.get_state())
        assert out["dynamics/steps"] == 120 and out["dynamics/frac_members_stopped_early"] == 0


def test_early_stopping_is_deterministic_and_draws_as_the_fixed_fit():
    train, held = overfit_data()
    runs = []
    for _ in range(2):
        ens = make(seed=4)
        g = torch.Generator().manual_seed(5)
        out = ens.fit(*train, steps=300, batch_size=16, generator=g, heldout=held, patience=2)
        runs.append((flat(ens), out, g.get_state()))
    torch.testing.assert_close(runs[0][0], runs[1][0], rtol=0, atol=0)
    assert runs[0][1] == runs[1][1] and runs[0][1]["dynamics/steps"] < 300
    g_fixed = torch.Generator().manual_seed(5)
    make(seed=4).fit(*train, steps=300, batch_size=16, generator=g_fixed)
    # stopped early, yet the generator is where the full fixed-step fit leaves it
    assert torch.equal(runs[0][2], g_fixed.get_state())


def test_early_stopping_with_a_task_without_heldout_data():
    """A trained task without held-out data is not judged: it keeps its last parameters and
    the others still stop on theirs; a task without any data stays untouched."""
    (obs, act, nxt), (ho, ha, hn) = overfit_data()
    train = [[x[0], x[1], x[2][:0]] for x in (obs, act, nxt)]
    held = [[x[0], x[1][:0], x[2][:0]] for x in (ho, ha, hn)]
    ens = make(seed=4)
    untouched = [w[2].detach().clone() for w in ens.weights]
    out = ens.fit(
        *train,
        steps=300,
        batch_size=16,
        generator=torch.Generator().manual_seed(5),
        heldout=held,
        patience=3,
    )
    assert out["dynamics/steps"] < 300
    assert out["dynamics/frac_members_stopped_early"] == 1.0  # one judged member, rolled back
    fixed = make(seed=4)  # the steps taken, without early stopping
    g = torch.Generator().manual_seed(5)
    fixed.fit(*train, steps=int(out["dynamics/steps"]), batch_size=16, generator=g)
    for w, w0, w_fixed in zip(ens.weights, untouched, fixed.weights, strict=True):
        torch.testing.assert_close(w[2], w0, rtol=0, atol=0)
        torch.testing.assert_close(w[1], w_fixed[1], rtol=0, atol=0)  # its last parameters
        assert not torch.equal(w[0], w_fixed[0])  # member 0 rolled back
