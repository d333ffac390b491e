"""Dynamics ratios that average one (`target.kernel: classifier`, `bandwidth: model_rmse`),
`target.rho_max: null`, `target.weighting: loss`, and smoke trainings of `dr2`."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import progress_numbers
from test_drae_kernels import A, D, K, M, ensemble, transfer_set

from drat_cli.api import TransferWindows
from drat_cli.targets.classifier import TransitionClassifier
from drat_cli.targets.dr2 import DR2Config, DR2Target
from drat_cli.targets.drae import DRAEConfig, DRAETarget, DRConfig, DRTarget
from drat_cli.targets.estimators import log_ratio_to_weight, slot_row_weights
from drat_cli.targets.kernels import smoothed_ratio_log_weight


# -- classifier ---------------------------------------------------------------------------
@pytest.fixture(autouse=True)
def _one_thread():
    """Small MLPs gain nothing from threads on shared cores (pytest -n 0 would use all)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


SIGMA, SHIFT = 0.5, (0.0, 0.3)  # s' = s + a + SHIFT[k] + SIGMA ε in task k


def gaussian_task(k: int, n: int, g: torch.Generator):
    s = torch.randn(n, 1, generator=g)
    a = torch.randn(n, 1, generator=g)
    return s, a, s + a + SHIFT[k] + SIGMA * torch.randn(n, 1, generator=g)


def true_log_w(s, a, s2, i: int, j: int) -> torch.Tensor:
    """log N(s'; s + a + b_j, σ²) − log N(s'; s + a + b_i, σ²): the known ratio."""
    m = (s2 - s - a)[:, 0]
    return ((m - SHIFT[i]) ** 2 - (m - SHIFT[j]) ** 2) / (2 * SIGMA**2)


def test_classifier_recovers_a_known_gaussian_density_ratio_with_mean_one():
    g = torch.Generator().manual_seed(0)
    train = [gaussian_task(k, 4000, g) for k in range(2)]
    held = [gaussian_task(k, 400, g) for k in range(2)]
    clf = TransitionClassifier(2, 1, 1, hidden=(64, 64), noise=0.1)
    diag = clf.fit(
        *[[t[f] for t in train] for f in range(3)],
        torch.Generator().manual_seed(1),
        heldout=tuple([t[f] for t in held] for f in range(3)),  # type: ignore[arg-type]
    )
    assert 0 < diag["classifier_steps"] < 1000  # stopped early on the held-out split
    s, a, s2 = gaussian_task(0, 20000, g)  # the source distribution: task 0's transitions
    n = s.shape[0]
    log_w = clf.log_ratio(
        torch.zeros(n, dtype=torch.long), torch.ones(n, dtype=torch.long), s, a, s2
    )
    truth = true_log_w(s, a, s2, 0, 1)
    rmse = float(((log_w - truth) ** 2).mean().sqrt())
    # stated tolerance: RMSE of log w under 0.15 nats (the true log w has std 0.6 here)
    assert float(truth.std()) == pytest.approx(0.6, abs=0.02)
    assert rmse < 0.15, rmse
    assert float(log_w.exp().mean()) == pytest.approx(1.0, rel=0.05)  # E_i[w] = 1
    # the reverse direction is the negative, and a task to itself is 0 exactly
    back = clf.log_ratio(
        torch.ones(n, dtype=torch.long), torch.zeros(n, dtype=torch.long), s, a, s2
    )
    torch.testing.assert_close(back, -log_w)
    same = clf.log_ratio(
        torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.long), s, a, s2
    )
    assert bool((same == 0).all())


def test_classifier_fit_is_deterministic_under_its_generator_and_clips():
    g = torch.Generator().manual_seed(3)
    data = [gaussian_task(k, 500, g) for k in range(2)]
    outs = []
    for _ in range(2):
        clf = TransitionClassifier(2, 1, 1, hidden=(8,), noise=0.1, max_log_w=0.25)
        clf.fit(
            *[[t[f] for t in data] for f in range(3)], torch.Generator().manual_seed(9), steps=30
        )
        s, a, s2 = data[0]
        outs.append(clf.log_ratio(torch.zeros(500).long(), torch.ones(500).long(), s, a, s2))
    assert torch.equal(outs[0], outs[1])
    assert float(outs[0].abs().max()) <= 0.25


def test_kernel_classifier_reads_the_fitted_classifier_and_clips_like_every_kernel():
    src, tgt, obs, act, nxt, valid = transfer_set()
    t = DRAETarget(replace(DRAEConfig(), kernel="classifier", rho_max=None))
    assert t.needs_classifier and t.needs_dynamics
    dyn = ensemble()
    with pytest.raises(ValueError, match="classifier"):
        t.dynamics_weights(src, tgt, obs, act, nxt, dyn, 0.0, valid=valid)
    clf = TransitionClassifier(K, D, A, hidden=(8,), noise=0.1)
    g = torch.Generator().manual_seed(0)
    per = [torch.randn(50, D, generator=g) for _ in range(K)]
    clf.fit(
        per, [torch.randn(50, A, generator=g) for _ in range(K)], [p + 1 for p in per], g, steps=5
    )
    dyn.classifier = clf
    w, diag = t.dynamics_weights(src, tgt, obs, act, nxt, dyn, 0.0, valid=valid)
    want = clf.log_ratio(
        src,
        tgt,
        torch.where(valid[..., None], obs, 0.0),
        torch.where(valid[..., None], act, 0.0),
        torch.where(valid[..., None], nxt, 0.0),
    ).exp()
    torch.testing.assert_close(w, want)
    assert "w_d_q50" in diag and diag["w_d_frac_clipped_high"] == 0.0


# -- bandwidth: model_rmse --------------------------------------------------------------
def test_heldout_rmse_per_dim_is_each_members_error_on_its_own_data():
    dyn = ensemble()
    g = torch.Generator().manual_seed(2)
    obs = [torch.randn(n, D, generator=g) for n in (3, 5, 0, 4)]
    act = [torch.randn(len(o), A, generator=g) for o in obs]
    nxt = [o + torch.randn(len(o), D, generator=g) for o in obs]
    got = dyn.heldout_rmse_per_dim(obs, act, nxt)
    for k in range(K):
        if len(obs[k]) == 0:
            assert bool(torch.isnan(got[k]).all())
            continue
        mean, _ = dyn.predict(torch.tensor([k]), obs[k], act[k])
        y = (nxt[k] - obs[k] - dyn.out_mean) / dyn.out_std
        want = ((y - mean) ** 2).mean(0).sqrt()
        torch.testing.assert_close(got[k], want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mode", ["joint", "per_dim"])
def test_model_rmse_bandwidth_is_the_held_out_rmse_of_the_target_task(mode):
    dyn = ensemble()
    src, tgt, obs, act, nxt, valid = transfer_set()
    rmse = torch.tensor([[0.5, 1.0, 2.0], [1.0, 1.0, 1.0], [0.3, 0.2, 0.1], [2.0, 3.0, 4.0]])
    t = DRAETarget(
        replace(DRAEConfig(), kernel="between-task", bandwidth="model_rmse", log_ratio=mode)
    )
    with pytest.raises(ValueError, match="heldout_rmse"):
        t.dynamics_weights(src, tgt, obs, act, nxt, dyn, 0.0, valid=valid)
    dyn.heldout_rmse = rmse
    w, _ = t.dynamics_weights(src, tgt, obs, act, nxt, dyn, 0.0, valid=valid)
    for m in range(M):
        j = int(tgt[m])
        mean, _ = dyn.predict(torch.tensor([j]), obs[m], act[m])
        y = (nxt[m] - obs[m] - dyn.out_mean) / dyn.out_std
        per_dim = -0.5 * (y - mean) ** 2 / rmse[j] ** 2
        log_w = per_dim.sum(-1) / (D if mode == "per_dim" else 1)
        n = int(valid[m].sum())
        torch.testing.assert_close(w[m, :n], log_w.exp()[:n], rtol=1e-4, atol=1e-7)


def test_model_rmse_is_refused_with_kernels_it_is_not_the_width_of():
    with pytest.raises(ValueError, match=r"kernel='paper'.*bandwidth=spread"):
        DRAETarget(replace(DRAEConfig(), bandwidth="model_rmse"))
    with pytest.raises(ValueError, match=r"bandwidth='wide' must be one of spread, model_rmse"):
        DRAETarget(replace(DRAEConfig(), bandwidth="wide"))


# -- rho_max: null ----------------------------------------------------------------------
def test_rho_max_null_leaves_the_weights_unclipped_above():
    x = torch.tensor([-2.0, 0.0, 1.5, 5.0, 1e4, math.nan])
    got = log_ratio_to_weight(x, 0.0, None)
    want = torch.tensor([math.exp(-2.0), 1.0, math.exp(1.5), math.exp(5.0), math.exp(60.0), 0.0])
    torch.testing.assert_close(got, want)
    assert log_ratio_to_weight(x, 0.0, 1.0).max() == 1.0  # the default clip, for comparison
    dyn = ensemble()
    src, tgt, obs, act, nxt, valid = transfer_set()
    kw = {"kernel": "smoothed-ratio"}
    free = DRAETarget(replace(DRAEConfig(), rho_max=None, **kw))
    w, diag = free.dynamics_weights(src, tgt, obs, act, nxt, dyn, 0.0, valid=valid)
    means, stds = dyn.predict_all_tasks(obs, act)
    rows = torch.arange(M)
    y = dyn.normalised_delta(obs, nxt)
    tau = means.std(dim=0, unbiased=False)
    log_w = smoothed_ratio_log_weight(
        y, means[tgt, rows], stds[tgt, rows], means[src, rows], stds[src, rows], tau
    )
    torch.testing.assert_close(w[valid], log_w.exp()[valid], rtol=1e-4, atol=1e-7)
    assert bool((w[valid] > 1).any())  # above the default clip
    assert diag["w_d_frac_clipped_high"] == 0.0


def test_rho_max_null_is_accepted_by_the_config():
    from drat_cli.compose import compose

    cfg = compose(
        "point-robot", "pearl", "air", "drae", preset="smoke", overrides=["target.rho_max=null"]
    )
    assert cfg.target.rho_max is None
    assert compose("point-robot", "pearl", "air", "drae", preset="smoke").target.rho_max == 1.0


# -- weighting: loss --------------------------------------------------------------------
def test_slot_row_weights_on_a_hand_example():
    w = torch.tensor([0.5, 1.5, 1.0, 0.0, 0.0, 3.0, 0.1, 0.1, 0.0])
    slot = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2])
    # slot 0: mean 1 → 0.5, 1.5, 1; slot 1: all 0 → 0; slot 2: mean 0.8 → 3.75, 0.125, 0.125, 0
    want = [0.5, 1.5, 1.0, 0.0, 0.0, 3.75, 0.125, 0.125, 0.0]
    assert slot_row_weights(w, slot).tolist() == pytest.approx(want)
    big = torch.tensor([10.0, 0.0, 0.0, 0.0])  # 10 / 2.5 = 4
    assert slot_row_weights(big, torch.zeros(4)).tolist() == pytest.approx([4.0, 0, 0, 0])
    huge = torch.tensor([12.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # 12 / 2 = 6, clipped to 5
    assert slot_row_weights(huge, torch.zeros(6)).tolist() == pytest.approx([5.0, 0, 0, 0, 0, 0])


def windows_for_weighting() -> TransferWindows:
    g = torch.Generator().manual_seed(4)
    b, h = 3, 4
    valid = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 0]], dtype=torch.bool)

    def f():
        return torch.randn(b, h, generator=g, dtype=torch.float64)

    return TransferWindows(
        reward=f(),
        done=torch.zeros(b, h, dtype=torch.bool),
        valid=valid,
        v=f(),
        q=f(),
        v_next=f(),
        v_target_next=f(),
        log_pi=0.3 * f(),
        behaviour_logp=0.3 * f(),
        w_d=torch.rand(b, h, generator=g, dtype=torch.float64) * 2,
        source_task=torch.zeros(b, dtype=torch.long),
        target_task=torch.ones(b, dtype=torch.long),
        v_target_model_next=f(),
        reward_model_next=f(),
    )


@pytest.mark.parametrize(
    "make",
    [
        lambda **kw: DRTarget(replace(DRConfig(), **kw)),
        lambda **kw: DRAETarget(replace(DRAEConfig(), **kw)),
        lambda **kw: DR2Target(replace(DR2Config(), **kw)),
    ],
    ids=["dr", "drae", "dr2"],
)
def test_weighting_loss_bootstraps_with_unit_weights_and_returns_w_d_as_row_weights(make):
    w = windows_for_weighting()
    loss = make(weighting="loss").targets(w, 0.9, 0.0)
    ones = TransferWindows(**{**w.__dict__, "w_d": torch.ones_like(w.w_d)})
    plain = make().targets(ones, 0.9, 0.0)
    torch.testing.assert_close(loss.targets, plain.targets)
    assert loss.row_weights is not None and plain.row_weights is None
    torch.testing.assert_close(loss.row_weights, torch.where(w.valid, w.w_d, 0.0))
    # the logged w_d is the weights' own, not the ones the bootstrap used
    assert loss.diagnostics["w_d_mean"] == pytest.approx(float(w.w_d[w.valid].mean()))
    with pytest.raises(ValueError, match=r"target.weighting='both' must be one of target, loss"):
        make(weighting="both")


def test_critic_rows_carry_the_self_normalised_weights_per_slot(monkeypatch):
    """The transfer component turns a target's row weights into w / mean_slot(w), clipped."""
    from drat_cli.transfer import component as comp

    out_w = {}

    class Target:
        name, horizon, needs_critic = "t", 4, True

        def targets(self, windows, gamma, rho_l):
            from drat_cli.api import TargetOutput

            out_w["w"], out_w["valid"] = windows.w_d.clone(), windows.valid.clone()
            return TargetOutput(torch.zeros_like(windows.w_d), {}, None, None, windows.w_d.clone())

    st = object.__new__(comp.SampleTransfer)
    st.target, st.device, st.horizon = Target(), torch.device("cpu"), 4
    st.settings = comp.TransferSettings(batch_size=6)
    st._diag_sums, st._diag_count, st._rho_var, st._rho_kept = {}, 0, [], []
    st.rho_l, st._weight_diag = 0.0, {}
    st.declared, st._warned = frozenset(), set()  # the target's declared diagnostics
    ts = _tiny_transfer_set()
    st.transfer_set = ts

    class Critic:
        discount, reward_scale, reward_field, behaviour_is_policy = 0.9, 1.0, "reward", True

        def window_values(self, obs, action, pre, next_obs, z, needs, window=None):
            from drat_cli.api import WindowValues

            zero = torch.zeros(obs.shape[:2])
            return WindowValues(zero, zero, zero, zero, zero)

    rows = st.critic_rows(np.array([0, 1]), torch.zeros(2, 1), Critic(), np.random.default_rng(0))
    assert rows is not None and rows.weight is not None
    raw = out_w["w"][out_w["valid"]]  # the target's row weights of the rows, in row order
    assert raw.numel() == len(rows) == 12  # 6 rows for each of the two slots
    torch.testing.assert_close(rows.weight, slot_row_weights(raw, rows.slot))
    s0 = raw[rows.slot == 0]
    torch.testing.assert_close(rows.weight[rows.slot == 0], (s0 / s0.mean()).clamp(0, 5))
    for s in (0, 1):  # self-normalised: each slot's weights average one unless clipped
        ws = rows.weight[rows.slot == s]
        if float(ws.max()) < 5.0:
            assert float(ws.mean()) == pytest.approx(1.0)


def _tiny_transfer_set():
    from drat_cli.transfer.windows import TransferSet

    g = torch.Generator().manual_seed(0)
    m, t = 4, 8
    data = {
        "obs": torch.randn(m, t, 1, generator=g),
        "action": torch.randn(m, t, 1, generator=g),
        "pre_tanh_action": torch.randn(m, t, 1, generator=g),
        "next_obs": torch.randn(m, t, 1, generator=g),
        "reward": torch.randn(m, t, generator=g),
        "dense_reward": torch.randn(m, t, generator=g),
        "terminal": torch.zeros(m, t, dtype=torch.bool),
        "behaviour_logp": torch.zeros(m, t),
        "valid": torch.ones(m, t, dtype=torch.bool),
        "step": torch.arange(t).expand(m, t).contiguous(),
    }
    return TransferSet(
        data=data,
        length=torch.full((m,), t),
        source_task=torch.tensor([1, 1, 0, 0]),
        target_task=torch.tensor([0, 0, 1, 1]),
        w_d=torch.rand(m, t, generator=g) * 3,
        offset=np.array([0, 2]),
        count=np.array([2, 2]),
    )


# -- smoke trainings ---------------------------------------------------------------------
SPARSE = ("--env", "point-robot-goal-params-sparse", "--preset", "smoke", "--quiet")


def finite_columns(run) -> dict[str, float]:
    rows = progress_numbers(run)
    assert rows
    last = {}
    for row in rows:
        for key, value in row.items():
            if key.startswith(("target/", "loss/", "dynamics/")) and value != "":
                assert math.isfinite(float(value)), (key, value)
                last[key] = float(value)
    return last


@pytest.mark.parametrize(
    "extra",
    [
        ("target.trace=is",),
        ("target.trace=retrace",),
        ("target.weighting=loss",),
        ("target.kernel=classifier", "target.rho_max=null"),
        ("target.bandwidth=model_rmse", "target.trace=retrace"),
    ],
    ids=["is", "retrace", "weighting-loss", "classifier", "model-rmse"],
)
def test_dr2_smoke_train_logs_finite_numbers(cli, tmp_path, extra):
    run = tmp_path / "run"
    cli("train", *SPARSE, "--relabel", "air", "--target", "dr2", "--run-dir", run, *extra)
    last = finite_columns(run)
    assert "target/w_d_mean" in last and "target/target_mean" in last
    assert last["target/reward_model_scored"] == 1.0  # the point family's state is its obs
    if "target.weighting=loss" in extra:
        assert "target/row_weight_frac_at_max" in last
    if "target.kernel=classifier" in extra:
        assert last["dynamics/classifier_steps"] >= 1
    if "target.bandwidth=model_rmse" in extra:
        assert last["dynamics/heldout_rmse_mean"] > 0


def test_drae_with_loss_weighting_and_the_classifier_smoke_trains(cli, tmp_path):
    run = tmp_path / "run"
    cli(
        "train",
        *SPARSE,
        "--relabel",
        "air",
        "--target",
        "drae",
        "--run-dir",
        run,
        "target.weighting=loss",
        "target.kernel=classifier",
    )
    last = finite_columns(run)
    assert "target/row_weight_frac_at_max" in last and "target/w_d_mean" in last


@pytest.mark.parametrize("extra", [(), ("target.weighting=loss",)], ids=["target", "loss"])
def test_maml_smoke_train_with_dr2(cli, tmp_path, extra):
    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        "point-robot",
        "--preset",
        "smoke",
        "--quiet",
        "--base",
        "maml",
        "--relabel",
        "air",
        "--target",
        "dr2",
        "--run-dir",
        run,
        *extra,
    )
    last = finite_columns(run)
    assert last["target/rho_pi_mean"] == 1.0  # on-policy pre-update data: ρπ = 1 exactly
    rows = progress_numbers(run)
    assert float(rows[-1]["maml/transfer_rows"]) > 0


def test_drat_check_dr2_passes(cli):
    from drat_cli.plugin_checks import check_names

    results = check_names(["dr2"])
    assert [(r.name, list(r.problems)) for r in results] == [("dr2", [])]
    out = cli("check", "dr2").output
    assert "dr2" in out


def test_dr2_on_a_locomotion_family_uses_the_relabelled_reward(cli, tmp_path):
    """hopper's reward reads x, which its observation drops: r̂_j cannot score ŝ'_j, and
    the relabelled r_j stands in (the `return` relabeler: tasks share one reward)."""
    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        "hopper-params",
        "--preset",
        "smoke",
        "--quiet",
        "--relabel",
        "return",
        "--target",
        "dr2",
        "--run-dir",
        run,
        "target.trace=retrace",
    )
    last = finite_columns(run)
    assert last["target/reward_model_scored"] == 0.0 and "target/target_mean" in last
