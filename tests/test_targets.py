"""Value-target plugins on hand-built TransferWindows, against plain-Python hand computations."""

from __future__ import annotations

import math
from dataclasses import asdict, replace
from importlib import metadata
from pathlib import Path

import pytest
import torch
import yaml

from drat_cli.api import TransferWindows, ValueTarget
from drat_cli.targets.drae import DRAETarget, DRTarget
from drat_cli.targets.estimators import drae_log_ratio, drae_weights, rho_l_update
from drat_cli.targets.importance import ISTarget
from drat_cli.targets.td import TDTarget
from drat_cli.transfer.dynamics import DynamicsEnsemble

GAMMA = 0.9
NAN, INF = math.nan, math.inf
REGISTRY = Path(__file__).resolve().parents[1] / "registry" / "targets"

# three windows of H = 4: full; terminal at t=1 then padding; truncated after t=2 (no done)
VALID = [[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 0]]
DONE = [[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]]
REWARD = [[0.5, -1.0, 2.0, 0.3], [1.0, 0.2, NAN, NAN], [0.0, 1.5, -0.5, NAN]]
V = [[1.0, 2.0, 0.5, -0.3], [0.7, 1.1, NAN, INF], [2.0, -1.0, 0.4, NAN]]
Q = [[0.8, 2.5, 0.1, 0.2], [0.9, 0.3, INF, NAN], [1.5, -0.7, 0.9, NAN]]
V_NEXT = [[1.9, 0.6, -0.2, 1.2], [1.0, 5.0, NAN, NAN], [-1.2, 0.5, 0.8, NAN]]
V_TARGET_NEXT = [[1.8, 0.5, -0.1, 1.3], [1.2, 4.0, NAN, NAN], [-1.1, 0.4, 0.7, NAN]]
LOG_PI = [[-1.0, -0.5, -2.0, -1.2], [-0.3, -0.9, NAN, NAN], [-1.5, 9.0, -0.4, NAN]]
BEHAVIOUR = [[-1.2, -0.8, -1.0, -1.5], [-0.5, -0.4, NAN, -INF], [-1.0, -1.0, -0.6, NAN]]
W_D = [[0.9, 1.2, 0.4, 1.0], [0.5, 0.8, NAN, NAN], [1.1, 0.3, 0.7, NAN]]


def windows(dtype=torch.float64, **changes) -> TransferWindows:
    f = {"dtype": dtype}
    fields = dict(
        reward=torch.tensor(REWARD, **f),
        done=torch.tensor(DONE, dtype=torch.bool),
        valid=torch.tensor(VALID, dtype=torch.bool),
        v=torch.tensor(V, **f),
        q=torch.tensor(Q, **f),
        v_next=torch.tensor(V_NEXT, **f),
        v_target_next=torch.tensor(V_TARGET_NEXT, **f),
        log_pi=torch.tensor(LOG_PI, **f),
        behaviour_logp=torch.tensor(BEHAVIOUR, **f),
        w_d=torch.tensor(W_D, **f),
        source_task=torch.tensor([1, 2, 0]),
        target_task=torch.tensor([0, 0, 2]),
    )
    fields.update(changes)
    return TransferWindows(**fields)


def weights(target, *args, rho_l: float = 0.0) -> torch.Tensor:
    """The weights alone (dynamics_weights also returns their diagnostics)."""
    w, diag = target.dynamics_weights(*args, rho_l=rho_l)
    assert all(math.isfinite(v) for v in diag.values())
    return w


def hand(kind: str, max_log_rho: float = 3.0, reward=REWARD, w_d=W_D):
    """Plain-Python recursion per window: targets, the kept clip(ρ_var, 0, 1), estimates."""
    targets = [[0.0] * 4 for _ in range(3)]
    estimates = [[0.0] * 4 for _ in range(3)]
    kept = []
    for b in range(3):
        n = sum(VALID[b])
        nxt_est = None
        for t in reversed(range(n)):
            rho = math.exp(min(LOG_PI[b][t] - BEHAVIOUR[b][t], max_log_rho))
            if DONE[b][t]:
                nxt = 0.0
            elif t == n - 1:
                nxt = V_TARGET_NEXT[b][t]
            else:
                nxt = nxt_est
            r, w = reward[b][t], w_d[b][t]
            if kind == "td":
                targets[b][t] = r + GAMMA * (1 - DONE[b][t]) * V_TARGET_NEXT[b][t]
                continue
            targets[b][t] = r + GAMMA * w * nxt
            if kind == "is":
                nxt_est = rho * (r + GAMMA * w * nxt)
            else:
                nxt_est = V[b][t] + rho * (r + GAMMA * w * nxt - Q[b][t])
            estimates[b][t] = nxt_est
            denom = GAMMA * rho * nxt
            if abs(denom) >= 1e-8:
                v_next = 0.0 if DONE[b][t] else V_NEXT[b][t]
                kept.append(min(max((rho * GAMMA * v_next - V[b][t]) / denom, 0.0), 1.0))
    as_t = torch.tensor
    return as_t(targets, dtype=torch.float64), kept, as_t(estimates, dtype=torch.float64)


def test_td_target():
    y, diag, *_ = TDTarget().targets(windows(), GAMMA)
    ref = hand("td")[0]
    torch.testing.assert_close(y, ref, rtol=0, atol=1e-12)
    assert torch.isfinite(y).all() and y[1, 2] == 0 and y[1, 3] == 0
    assert TDTarget.needs_dynamics is False and math.isfinite(diag["target_mean"])


@pytest.mark.parametrize("cls,kind", [(DRTarget, "dr"), (DRAETarget, "dr"), (ISTarget, "is")])
def test_recursive_targets_match_hand(cls, kind):
    target = cls()
    y, diag, *_ = target.targets(windows(), GAMMA)
    ref, kept, est = hand(kind)
    assert y.shape == (3, 4) and y.dtype == torch.float64
    torch.testing.assert_close(y, ref, rtol=0, atol=1e-12)
    assert torch.isfinite(y).all() and (y[~torch.tensor(VALID, dtype=torch.bool)] == 0).all()
    assert all(math.isfinite(v) for v in diag.values()), diag
    assert diag["rho_pi_frac_clipped"] == pytest.approx(1 / 9)  # 9 - (-1) > 3, clamped
    assert diag["rho_var_frac_kept"] == pytest.approx(len(kept) / 9)
    assert len(kept) == 8  # the terminal step has V_DR(s') = 0 and is left out
    # `values` gives the estimates themselves
    torch.testing.assert_close(target.values(windows(), GAMMA), est, rtol=0, atol=1e-12)


def test_hand_computation_is_sensitive():
    """The reference differs between estimators, clamp settings and weights (no tautology)."""
    dr = hand("dr")[0]
    assert (dr - hand("is")[0]).abs().max() > 0.1
    assert (dr - hand("dr", max_log_rho=20.0)[0]).abs().max() > 0.1
    y, _, *_ = DRTarget(replace(DRTarget.Config(), max_log_rho_pi=20.0)).targets(windows(), GAMMA)
    torch.testing.assert_close(y, hand("dr", max_log_rho=20.0)[0], rtol=0, atol=1e-10)
    w2 = [[2.0 * w for w in row] for row in W_D]
    y2, _, *_ = DRTarget().targets(windows(w_d=torch.tensor(w2, dtype=torch.float64)), GAMMA)
    torch.testing.assert_close(y2, hand("dr", w_d=w2)[0], rtol=0, atol=1e-12)
    assert (y2 - dr).abs().max() > 0.1


def test_float32_windows():
    y, _, *_ = DRAETarget().targets(windows(torch.float32), GAMMA)
    assert y.dtype == torch.float32 and torch.isfinite(y).all()
    torch.testing.assert_close(y.double(), hand("dr")[0], rtol=1e-5, atol=1e-5)


def test_rho_var_terms_feed_rho_l_update_and_targets_hold_no_state():
    target = DRAETarget()
    kept = hand("dr")[1]
    r2 = [
        [x + 0.5 if isinstance(x, float) and math.isfinite(x) else x for x in row] for row in REWARD
    ]
    kept2 = hand("dr", reward=r2)[1]
    a = target.targets(windows(), GAMMA)
    b = target.targets(windows(reward=torch.tensor(r2, dtype=torch.float64)), GAMMA)
    expected = (sum(kept) + sum(kept2)) / (len(kept) + len(kept2))
    assert 0.0 < expected < 1.0
    got = rho_l_update([a.rho_var, b.rho_var], [a.rho_var_kept, b.rho_var_kept])
    assert got == pytest.approx(expected, abs=1e-12)
    assert int(a.rho_var_kept.sum()) + int(b.rho_var_kept.sum()) == 16
    assert a.diagnostics["rho_var_mean"] == pytest.approx(sum(kept) / len(kept))
    # ρ_l is an argument (the transfer component owns it), reported back as given
    assert target.targets(windows(), GAMMA, rho_l=expected).diagnostics["rho_l"] == expected
    assert target.state_dict() == {}


def test_only_drae_weights_move_rho_l():
    assert DRAETarget().updates_rho_l and ISTarget().updates_rho_l
    assert not DRTarget().updates_rho_l and not TDTarget().updates_rho_l
    is_direct = ISTarget(replace(ISTarget.Config(), dynamics_weight="direct"))
    assert not is_direct.updates_rho_l
    out = DRTarget().targets(windows(), GAMMA)
    assert rho_l_update([out.rho_var], [out.rho_var_kept]) > 0.0  # reported, not applied
    assert TDTarget().targets(windows(), GAMMA).rho_var is None


def test_declared_members():
    for target in (TDTarget(), ISTarget(), DRTarget(), DRAETarget()):
        assert isinstance(target, ValueTarget)
        assert target.horizon == (1 if target.name == "td" else 20)
        assert target.needs_critic == (target.name != "td")
        assert "target_mean" in target.metrics


@pytest.fixture(scope="module")
def dynamics():
    torch.manual_seed(0)
    ens = DynamicsEnsemble(3, 2, 1, hidden=(16,), generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    obs, act = torch.randn(3, 64, 2, generator=g), torch.randn(3, 64, 1, generator=g)
    ens.fit(obs, act, obs + 0.1 * act, steps=30, batch_size=32, generator=g)
    batch = (torch.randn(4, 5, 2, generator=g), torch.randn(4, 5, 1, generator=g))
    return ens, batch


def test_dynamics_weights(dynamics):
    ens, (obs, act) = dynamics
    nxt = obs + 0.1 * act + 0.05
    src, tgt = torch.tensor([0, 1, 2, 0]), torch.tensor([1, 2, 0, 2])
    lp_j = ens.log_prob(tgt, obs, act, nxt)
    lp_i = ens.log_prob(src, obs, act, nxt)

    w_dr = weights(DRTarget(), src, tgt, obs, act, nxt, ens)
    assert w_dr.shape == (4, 5)
    torch.testing.assert_close(w_dr, torch.exp((lp_j - lp_i).clamp(-10, 10)))
    cfg_pd = replace(DRTarget.Config(), log_ratio="per_dim")
    w_pd = weights(DRTarget(cfg_pd), src, tgt, obs, act, nxt, ens)
    torch.testing.assert_close(w_pd, torch.exp((lp_j - lp_i) / 2))

    w = weights(DRAETarget(), src, tgt, obs, act, nxt, ens, rho_l=0.05)
    sigma = ens.min_std(tgt, obs, act)
    torch.testing.assert_close(w, drae_weights(lp_j, sigma, 2, rho_l=0.05))
    assert (w >= 0.05).all() and (w <= 1.0).all()
    # σ = the smallest predicted std makes the raw ratio ≤ 1, so rho_max never bites
    assert (drae_log_ratio(lp_j, sigma, 2) <= 1e-6).all()
    w_sig = weights(
        DRAETarget(replace(DRAETarget.Config(), sigma=0.01)), src, tgt, obs, act, nxt, ens
    )
    torch.testing.assert_close(w_sig, drae_weights(lp_j, 0.01, 2, rho_l=0.0))

    # IST keeps DRaT's weights by default; `direct` and `none` are the alternatives
    torch.testing.assert_close(
        weights(ISTarget(), src, tgt, obs, act, nxt, ens),
        weights(DRAETarget(), src, tgt, obs, act, nxt, ens),
    )
    is_direct = ISTarget(replace(ISTarget.Config(), dynamics_weight="direct"))
    torch.testing.assert_close(weights(is_direct, src, tgt, obs, act, nxt, ens), w_dr)
    is_none = ISTarget(replace(ISTarget.Config(), dynamics_weight="none"))
    assert is_none.needs_dynamics is False and ISTarget().needs_dynamics is True
    assert (weights(is_none, src, tgt, obs, act, nxt, None) == 1).all()
    assert (weights(TDTarget(), src, tgt, obs, act, nxt, None) == 1).all()
    with pytest.raises(ValueError):
        weights(DRAETarget(), src, tgt, obs, act, nxt, None)


def test_extreme_dynamics_weights_are_finite(dynamics):
    ens, (obs, act) = dynamics
    far = obs + 1e4  # log-densities of order −1e9
    src, tgt = torch.tensor([0, 1, 2, 0]), torch.tensor([1, 2, 0, 2])
    for target in (DRTarget(), DRAETarget()):
        w = weights(target, src, tgt, obs, act, far, ens)
        assert torch.isfinite(w).all()
    # NaN-padded steps: finite weights, and the valid steps keep their σ and weights
    obs_pad, act_pad, nxt_pad = obs.clone(), act.clone(), (obs + 0.1 * act).clone()
    obs_pad[:, -1], act_pad[:, -1], nxt_pad[:, -1] = math.nan, math.nan, math.nan
    w_pad = weights(DRAETarget(), src, tgt, obs_pad, act_pad, nxt_pad, ens)
    w_ref = weights(DRAETarget(), src, tgt, obs[:, :-1], act[:, :-1], nxt_pad[:, :-1], ens)
    assert torch.isfinite(w_pad).all()
    torch.testing.assert_close(w_pad[:, :-1], w_ref)


def test_configs_entry_points_and_registry_yaml():
    for cls, name in ((TDTarget, "td"), (ISTarget, "is"), (DRTarget, "dr"), (DRAETarget, "drae")):
        cfg = cls.Config()
        # td reads single steps: it has no window length to set (`drat config show` shows none)
        assert cfg.name == name and getattr(cfg, "horizon", None) == (None if name == "td" else 20)
        assert cls(cfg).name == name
        data = yaml.safe_load((REGISTRY / f"{name}.yaml").read_text())
        assert data == {"target": {"name": name}}  # defaults live in the dataclass only
        assert asdict(cfg)["name"] == name
    found = {ep.name: ep.load() for ep in metadata.entry_points(group="drat.targets")}
    assert found["td"] is TDTarget and found["is"] is ISTarget
    assert found["dr"] is DRTarget and found["drae"] is DRAETarget
    drae_cfg = DRAETarget.Config()
    assert drae_cfg.sigma is None and drae_cfg.rho_max == 1.0 and drae_cfg.log_ratio == "joint"
    with pytest.raises(ValueError):
        DRAETarget(replace(drae_cfg, log_ratio="bogus"))


def test_direct_dr_targets_stay_finite_on_long_windows():
    b, h = 2, 40
    ones = torch.ones(b, h)
    w = TransferWindows(
        reward=ones,
        done=torch.zeros(b, h, dtype=torch.bool),
        valid=torch.ones(b, h, dtype=torch.bool),
        v=ones,
        q=ones,
        v_next=ones,
        v_target_next=ones,
        log_pi=3.0 * ones,
        behaviour_logp=0.0 * ones,
        w_d=math.exp(10.0) * ones,
        source_task=torch.tensor([0, 1]),
        target_task=torch.tensor([1, 0]),
    )
    for target in (DRTarget(), ISTarget(), DRAETarget()):
        y, diag, *_ = target.targets(w, 0.99)
        assert torch.isfinite(y).all() and y.abs().max() <= 1e6
        assert torch.isfinite(target.values(w, 0.99)).all()
        assert all(math.isfinite(v) for v in diag.values())
        assert diag["target_frac_at_bound"] > 0.5


# -- drae-mb (ours): r + γ[V̄(ŝ'_j) + w_d (V_DR(s') − V̄(s'))] -------------------------------
V_MODEL = [[1.5, 0.1, 0.3, 0.9], [0.2, 3.0, NAN, NAN], [-0.8, 0.6, 1.1, NAN]]


def test_drae_mb_equals_its_formula_by_hand():
    """Each step's target from DRaE's own V_DR (hand recursion of the windows) and V̄ at ŝ'."""
    from drat_cli.targets.drae import DRAEMBConfig, DRAEMBTarget

    mb = DRAEMBTarget(DRAEMBConfig(kernel="paper"))
    w = windows(v_target_model_next=torch.tensor(V_MODEL, dtype=torch.float64))
    y = mb.targets(w, GAMMA, 0.0).targets
    v_dr = DRAETarget().values(windows(), GAMMA)  # V_DR(s_t), the same recursion as drae
    for b in range(3):
        last = sum(VALID[b]) - 1
        for t in range(last + 1):
            if DONE[b][t]:
                want = REWARD[b][t]
            else:
                # V_DR(s_{t+1}): the next step's estimate, or V̄(s_{t+1}) after the last step
                nxt = float(v_dr[b, t + 1]) if t < last else V_TARGET_NEXT[b][t]
                want = REWARD[b][t] + GAMMA * (
                    V_MODEL[b][t] + W_D[b][t] * (nxt - V_TARGET_NEXT[b][t])
                )
            assert float(y[b, t]) == pytest.approx(want, rel=1e-12, abs=1e-12)
        assert all(float(y[b, t]) == 0.0 for t in range(last + 1, 4))  # padding
    with pytest.raises(ValueError, match="v_target_model_next"):
        mb.targets(windows(), GAMMA, 0.0)


def test_drae_mb_is_drae_with_unit_weights_and_an_exact_model():
    """w_d = 1 and ŝ'_j = s' (so V̄(ŝ'_j) = V̄(s')): drae-mb's target is drae's."""
    from drat_cli.targets.drae import DRAEMBConfig, DRAEMBTarget

    ones = torch.ones(3, 4, dtype=torch.float64)
    exact = torch.tensor(V_TARGET_NEXT, dtype=torch.float64)
    mb = DRAEMBTarget(DRAEMBConfig()).targets(
        windows(w_d=ones, v_target_model_next=exact), GAMMA, 0.0
    )
    drae = DRAETarget().targets(windows(w_d=ones), GAMMA, 0.0)
    assert torch.allclose(mb.targets, drae.targets, rtol=0, atol=1e-12)
    assert DRAEMBTarget().needs_model_next and DRAEMBTarget().needs_dynamics
    assert not DRAETarget().needs_model_next and not TDTarget.needs_model_next
    assert DRAEMBTarget().kernel == "between-task"  # its default kernel
