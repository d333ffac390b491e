"""`dr2` (doubly robust in the policy and the dynamics) against an independent hand
recursion and against the exact values of a small tabular MDP pair; `dr` and `drae` fail
the same exactness test when w_d < 1, so it can fail."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drat_cli.api import TransferWindows
from drat_cli.targets.dr2 import DR2Config, DR2Target
from drat_cli.targets.drae import DRAETarget, DRTarget

GAMMA = 0.9


# -- an independent hand recursion (plain Python) -----------------------------------------
def hand_dr2(w: TransferWindows, gamma: float, trace: str) -> tuple[list, list]:
    """V_DR2 and y of the valid steps, window after window (flat lists), with plain loops."""
    ests, ys = [], []
    for b in range(w.valid.shape[0]):
        n = int(w.valid[b].sum())
        est, y = [0.0] * n, [0.0] * n
        nxt = None
        for t in range(n - 1, -1, -1):
            rm = float(w.reward_model_next[b, t])
            rho = math.exp(min(float(w.log_pi[b, t] - w.behaviour_logp[b, t]), 3.0))
            c = rho if trace == "is" else min(1.0, rho)
            if bool(w.done[b, t]):
                y_t = rm  # V = 0 after a terminal state: nothing after r̂_j
            else:
                v_bar = float(w.v_target_next[b, t])
                v_next = v_bar if nxt is None else nxt  # the bootstrap V̄(s_{t+1}) at the end
                model = float(w.v_target_model_next[b, t])
                y_t = rm + gamma * (model + float(w.w_d[b, t]) * (v_next - v_bar))
            est[t] = float(w.v[b, t]) + c * (y_t - float(w.q[b, t]))
            y[t] = y_t
            nxt = est[t]
        ests += est
        ys += y
    return ests, ys


def valid_lists(x: torch.Tensor, valid: torch.Tensor) -> list[float]:
    """The valid steps of `x`, window after window (valid steps are a prefix)."""
    return [float(v) for row, m in zip(x, valid, strict=True) for v in row[: int(m.sum())]]


def random_windows(rng: np.random.Generator, b: int = 7, h: int = 5) -> TransferWindows:
    """Random (inexact) critic values; padding after terminals and after truncation; garbage
    (NaN, inf) on padded steps, which must never enter."""
    lengths = rng.integers(1, h + 1, size=b)
    valid = np.arange(h)[None, :] < lengths[:, None]
    done = np.zeros((b, h), dtype=bool)
    for k in range(b):
        if rng.random() < 0.5:  # a terminal last step, padding after it (if any)
            done[k, lengths[k] - 1] = True

    def f(lo: float = -2.0, hi: float = 2.0) -> torch.Tensor:
        x = rng.uniform(lo, hi, size=(b, h))
        x[~valid] = math.nan
        return torch.tensor(x)

    log_rho = rng.uniform(math.log(0.1), math.log(10.0), size=(b, h))
    w_d = rng.uniform(0.0, 2.0, size=(b, h))
    w_d[~valid] = math.inf
    return TransferWindows(
        reward=f(),
        done=torch.tensor(done),
        valid=torch.tensor(valid),
        v=f(),
        q=f(),
        v_next=f(),
        v_target_next=f(),
        log_pi=torch.tensor(log_rho - 1.0),
        behaviour_logp=torch.full((b, h), -1.0, dtype=torch.float64),
        w_d=torch.tensor(w_d),
        source_task=torch.zeros(b, dtype=torch.long),
        target_task=torch.ones(b, dtype=torch.long),
        v_target_model_next=f(),
        reward_model_next=f(),
    )


@pytest.mark.parametrize("trace", ["is", "retrace"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dr2_matches_a_hand_recursion_on_random_windows(trace, seed):
    w = random_windows(np.random.default_rng(seed))
    target = DR2Target(DR2Config(trace=trace))
    out = target.targets(w, GAMMA, 0.0)
    est = target.values(w, GAMMA)
    want_est, want_y = hand_dr2(w, GAMMA, trace)
    assert valid_lists(out.targets, w.valid) == pytest.approx(want_y, abs=1e-12)
    assert valid_lists(est, w.valid) == pytest.approx(want_est, abs=1e-12)
    assert bool(torch.isfinite(out.targets).all()) and bool((out.targets[~w.valid] == 0).all())
    assert out.row_weights is None  # weighting: target


# -- a tabular MDP pair: exact values by a linear solve ------------------------------------
class TabularPair:
    """Deterministic dynamics f_i (the data's) and f_j (the target task's), shared
    terminations (a terminal (s, a) ends the episode in both tasks), task j's reward
    r_j(s, a, s') reading the next state, a target policy π; V_j^π, Q_j^π exactly."""

    def __init__(self, seed: int, n_s: int = 7, n_a: int = 3, same_dynamics: bool = False):
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.f_i = rng.integers(0, n_s, size=(n_s, n_a))
        self.f_j = self.f_i.copy() if same_dynamics else rng.integers(0, n_s, size=(n_s, n_a))
        if not same_dynamics:
            assert (self.f_i != self.f_j).mean() > 0.5
        self.term = rng.random((n_s, n_a)) < 0.15
        self.r = rng.uniform(-1.0, 1.0, size=(n_s, n_a, n_s))
        logits = rng.normal(size=(n_s, n_a))
        self.pi = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
        s_idx = np.arange(n_s)[:, None]
        r_model = self.r[s_idx, np.arange(n_a)[None, :], self.f_j]  # r_j(s, a, f_j(s, a))
        p = np.zeros((n_s, n_s))
        for s in range(n_s):
            for a in range(n_a):
                if not self.term[s, a]:
                    p[s, self.f_j[s, a]] += self.pi[s, a]
        self.v = np.linalg.solve(np.eye(n_s) - GAMMA * p, (self.pi * r_model).sum(-1))
        self.q = r_model + GAMMA * (~self.term) * self.v[self.f_j]
        self.n_s, self.n_a = n_s, n_a

    def windows(self, b: int, h: int, w_d_range: tuple[float, float]) -> TransferWindows:
        """Windows of trajectories of task i under a uniform behaviour policy, seen from
        task j with the exact critic and the exact model of task j; random ρπ in [0.1, 10]
        (the exactness holds for any), random w_d; some windows truncated."""
        rng = self.rng
        shape = (b, h)
        z = {k: np.zeros(shape) for k in ("reward", "v", "q", "vn", "rm", "vm")}
        valid, done = np.zeros(shape, bool), np.zeros(shape, bool)
        for k in range(b):
            s = int(rng.integers(self.n_s))
            stop = int(rng.integers(1, h + 1)) if rng.random() < 0.3 else h  # truncated
            for t in range(stop):
                a = int(rng.integers(self.n_a))
                s2, s2_j = int(self.f_i[s, a]), int(self.f_j[s, a])
                valid[k, t] = True
                done[k, t] = bool(self.term[s, a])
                z["reward"][k, t] = self.r[s, a, s2]  # relabelled: r_j of the observed s'
                z["v"][k, t], z["q"][k, t] = self.v[s], self.q[s, a]
                z["vn"][k, t] = self.v[s2]
                z["rm"][k, t] = self.r[s, a, s2_j]  # r̂_j: at the model's next state
                z["vm"][k, t] = self.v[s2_j]
                if done[k, t]:
                    break
                s = s2
        t64 = {k: torch.tensor(v) for k, v in z.items()}
        log_rho = rng.uniform(math.log(0.1), math.log(10.0), size=shape)
        self.last = (t64["v"], t64["q"], torch.tensor(valid))
        return TransferWindows(
            reward=t64["reward"],
            done=torch.tensor(done),
            valid=torch.tensor(valid),
            v=t64["v"],
            q=t64["q"],
            v_next=t64["vn"],
            v_target_next=t64["vn"],  # V̄ = V = V_j^π
            log_pi=torch.tensor(log_rho),
            behaviour_logp=torch.zeros(shape, dtype=torch.float64),
            w_d=torch.tensor(rng.uniform(*w_d_range, size=shape)),
            source_task=torch.zeros(b, dtype=torch.long),
            target_task=torch.ones(b, dtype=torch.long),
            v_target_model_next=t64["vm"],
            reward_model_next=t64["rm"],
        )


def max_error(target, w: TransferWindows, q_true, v_true, valid) -> tuple[float, float]:
    y = target.targets(w, GAMMA, 0.0).targets
    est = target.values(w, GAMMA)
    return float((y - q_true)[valid].abs().max()), float((est - v_true)[valid].abs().max())


@pytest.mark.parametrize("trace", ["is", "retrace"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_dr2_is_exact_with_an_exact_critic_and_model_and_dr_drae_are_not(trace, seed):
    mdp = TabularPair(seed)
    w = mdp.windows(b=40, h=8, w_d_range=(0.0, 2.0))
    v_true, q_true, valid = mdp.last
    assert bool(w.done.any()) and bool((~w.valid).any())  # terminals and padding present
    dr2 = DR2Target(DR2Config(trace=trace))
    err_q, err_v = max_error(dr2, w, q_true, v_true, valid)
    assert err_q < 1e-9 and err_v < 1e-9
    # the same windows through the hand recursion: the truth as well
    want_est, want_y = hand_dr2(w, GAMMA, trace)
    assert want_y == pytest.approx(valid_lists(q_true, valid), abs=1e-9)
    assert want_est == pytest.approx(valid_lists(v_true, valid), abs=1e-9)
    # dr's and drae's recursion (Eq. 5) on the same data with w_d < 1: not the truth
    w_low = mdp.windows(b=40, h=8, w_d_range=(0.0, 0.9))
    v_true, q_true, valid = mdp.last
    assert max(max_error(dr2, w_low, q_true, v_true, valid)) < 1e-9
    for other in (DRTarget(), DRAETarget()):
        err_q, err_v = max_error(other, w_low, q_true, v_true, valid)
        assert err_q > 0.05 and err_v > 0.05, (other.name, err_q, err_v)


@pytest.mark.parametrize("seed", [0, 1])
def test_where_the_tasks_share_dynamics_dr_collapses_only_when_w_d_is_below_one(seed):
    """ŝ'_j = s' (exact model, same dynamics): DR is exact at w_d = 1, and w_d < 1 alone
    breaks it (each step adds γ(w_d − 1)V); dr2 stays exact."""
    mdp = TabularPair(seed, same_dynamics=True)
    w_one = mdp.windows(b=30, h=8, w_d_range=(1.0, 1.0))
    v_true, q_true, valid = mdp.last
    for target in (DRTarget(), DRAETarget(), DR2Target()):
        assert max(max_error(target, w_one, q_true, v_true, valid)) < 1e-9, target.name
    w_low = mdp.windows(b=30, h=8, w_d_range=(0.0, 0.9))
    v_true, q_true, valid = mdp.last
    assert max(max_error(DR2Target(), w_low, q_true, v_true, valid)) < 1e-9
    for target in (DRTarget(), DRAETarget()):
        err_q, err_v = max_error(target, w_low, q_true, v_true, valid)
        assert err_q > 0.05 and err_v > 0.05, (target.name, err_q, err_v)


def test_a_reward_correction_at_the_observed_next_state_would_break_exactness():
    """Adding w_d (r_j(s, a, s') − r̂_j) to the target (the observed s' is task i's) moves
    it off Q_j^π wherever the two next states' rewards differ: dr2 does not add it."""
    mdp = TabularPair(5)
    w = mdp.windows(b=40, h=8, w_d_range=(0.2, 2.0))
    v_true, q_true, valid = mdp.last
    y = DR2Target().targets(w, GAMMA, 0.0).targets
    corrected = y + w.w_d * (w.reward - w.reward_model_next)
    assert float((y - q_true)[valid].abs().max()) < 1e-9
    assert float((corrected - q_true)[valid].abs().max()) > 0.05


# -- its two limits ---------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dr2_equals_dr_at_unit_weights_when_the_model_predicts_s_prime(seed):
    w = random_windows(np.random.default_rng(seed))
    ones = torch.where(w.valid, 1.0, math.nan).double()
    w1 = TransferWindows(
        **{
            **w.__dict__,
            "w_d": ones,
            "v_target_model_next": w.v_target_next,  # ŝ'_j = s'
            "reward_model_next": w.reward,  # so r̂_j = r_j
        }
    )
    a, b = DR2Target().targets(w1, GAMMA, 0.0), DRTarget().targets(w1, GAMMA, 0.0)
    assert torch.allclose(a.targets, b.targets, atol=1e-12, rtol=0)
    assert torch.allclose(
        DR2Target().values(w1, GAMMA), DRTarget().values(w1, GAMMA), atol=1e-12, rtol=0
    )


@pytest.mark.parametrize("trace", ["is", "retrace"])
def test_dr2_at_zero_weight_is_the_one_step_model_based_target(trace):
    w = random_windows(np.random.default_rng(7))
    w0 = TransferWindows(**{**w.__dict__, "w_d": torch.zeros_like(w.w_d)})
    y = DR2Target(DR2Config(trace=trace)).targets(w0, GAMMA, 0.0).targets
    model = torch.where(w.done, 0.0, w.v_target_model_next)
    want = torch.where(w.valid, w.reward_model_next + GAMMA * model, 0.0)
    assert torch.allclose(y, want, atol=1e-12, rtol=0)


def test_dr2_refuses_windows_without_the_model_fields_and_bad_traces():
    w = random_windows(np.random.default_rng(0))
    bare = TransferWindows(**{**w.__dict__, "reward_model_next": None})
    with pytest.raises(ValueError, match="reward_model_next"):
        DR2Target().targets(bare, GAMMA, 0.0)
    with pytest.raises(ValueError, match=r"target.trace='tree' must be one of is, retrace"):
        DR2Target(DR2Config(trace="tree"))
    t = DR2Target()
    assert t.needs_model_next and t.needs_dynamics and not t.updates_rho_l  # rho_l: zero


# -- r̂_j in the transfer component ------------------------------------------------------
def test_model_rewards_score_the_models_next_state_where_the_state_is_the_observation():
    from types import SimpleNamespace

    from drat_cli.transfer.component import SampleTransfer

    def reward(ids, state, action, next_state, dense=False):
        return ids * 10.0 + next_state[..., 0] + (100.0 if dense else 0.0) + 0 * action[..., 0]

    rng = np.random.default_rng(0)
    m, t = 2, 3
    obs = rng.normal(size=(m, t, 2))
    valid = np.array([[1, 1, 1], [1, 1, 0]], dtype=bool)
    batch = SimpleNamespace(
        target_task=np.array([1, 0]),
        state=obs,
        obs=obs.astype(np.float32),
        next_state=obs + 1.0,
        action=rng.normal(size=(m, t, 1)),
    )
    order = [1, 0]  # the transfer set is sorted by target task
    pred = torch.tensor(rng.normal(size=(m, t, 2)), dtype=torch.float32)
    ts = SimpleNamespace(
        data={
            "valid": torch.tensor(valid[order]),
            "model_next_obs": pred,
            "reward": torch.full((m, t), -7.0),
            "dense_reward": torch.full((m, t), -8.0),
        },
        target_task=torch.tensor([0, 1]),
    )
    st = object.__new__(SampleTransfer)
    st.family = SimpleNamespace(state_dim=2, obs_dim=2, reward=reward)
    out = st.model_rewards(batch, ts)  # type: ignore[arg-type]
    assert st.reward_model_scored
    want = ts.target_task[:, None].float() * 10 + pred[..., 0]
    want = torch.where(ts.data["valid"], want, 0.0)
    torch.testing.assert_close(out["model_reward"], want)
    torch.testing.assert_close(
        out["model_dense_reward"], torch.where(ts.data["valid"], want + 100, 0.0)
    )
    # a family whose reward reads state the observation lacks: the relabelled r_j stands in
    st.family = SimpleNamespace(state_dim=3, obs_dim=2, reward=reward)
    out = st.model_rewards(batch, ts)  # type: ignore[arg-type]
    assert out["model_reward"] is ts.data["reward"] and not st.reward_model_scored
    assert out["model_dense_reward"] is ts.data["dense_reward"]
