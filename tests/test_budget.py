"""Equal transferred-row budget for every value target, and padding kept out of DRaE's σ,
ρ_l and weight diagnostics under `kernel: paper` (docs/design.md, "The estimators")."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from test_drae_kernels import K, ensemble, garbage, transfer_set
from test_transfer import N_TASKS, RecordingCritic, coded_batch, make_transfer

from drat_cli.api import TransferWindows
from drat_cli.targets.drae import DRAEConfig, DRAETarget, DRConfig, DRTarget
from drat_cli.targets.estimators import rho_l_update
from drat_cli.targets.importance import ISConfig, ISTarget
from drat_cli.targets.td import TDTarget
from drat_cli.transfer.windows import TransferSet, sample_budget_windows

# trajectories (source -> target) of several lengths, two shorter than H = 4
SOURCES, TARGETS, LENGTHS = [0, 0, 1, 2, 3, 0], [1, 2, 3, 1, 2, 2], [6, 4, 6, 2, 6, 3]


def targets(horizon: int) -> dict[str, object]:
    return {
        "td": TDTarget(),
        "is": ISTarget(replace(ISConfig(), horizon=horizon)),
        "dr": DRTarget(replace(DRConfig(), horizon=horizon)),
        "drae": DRAETarget(replace(DRAEConfig(), horizon=horizon)),
    }


@pytest.mark.parametrize("horizon", [1, 4, 5, 20])
def test_every_target_gets_the_same_rows_per_slot(horizon):
    batch = coded_batch(SOURCES, TARGETS, lengths=LENGTHS, terminal_at_end=True)
    slot_tasks = np.array([2, 0, 1, 2, 3, 1])  # task 0 has no D_0: its slot gets nothing
    z = torch.randn(len(slot_tasks), 5, generator=torch.Generator().manual_seed(0))
    counts = {}
    for name, target in targets(horizon).items():
        transfer = make_transfer(batch, target)  # TransferSettings.batch_size = 12
        # the transfer set as `prepare` builds it (w_d = 1: the row count does not need p_ψ)
        transfer.transfer_set = TransferSet.from_batch(batch, N_TASKS, None)
        rows = transfer.critic_rows(slot_tasks, z, RecordingCritic(), np.random.default_rng(4))
        assert rows is not None
        assert bool(torch.isfinite(rows.target).all()), name
        counts[name] = np.bincount(rows.slot.numpy(), minlength=len(slot_tasks)).tolist()
    assert all(c == [12, 0, 12, 12, 12, 12] for c in counts.values()), counts


@pytest.mark.parametrize("budget,horizon", [(12, 4), (12, 5), (8, 20), (32, 20), (7, 1)])
def test_budget_windows_cut_the_last_window_and_skip_padding(budget, horizon):
    batch = coded_batch(SOURCES, TARGETS, lengths=LENGTHS)
    ts = TransferSet.from_batch(batch, N_TASKS, None)
    slot_tasks = np.array([1, 2, 3, 0])
    win, slots, rows = sample_budget_windows(
        ts, slot_tasks, budget, horizon, np.random.default_rng(2)
    )
    valid = win["valid"]
    per_slot = torch.zeros(len(slot_tasks), dtype=torch.long).index_add_(0, slots, valid.sum(-1))
    assert per_slot.tolist() == [budget, budget, budget, 0]
    assert bool((slots[1:] >= slots[:-1]).all())  # grouped by slot
    assert bool(valid.any(-1).all())  # no empty window
    # valid steps form a prefix of every window (a cut bootstraps from V̄ there)
    assert bool((valid.cummin(-1).values == valid).all())
    # long trajectories only, windows inside them (`inside`, before): exactly ⌈budget / H⌉
    # windows, the last one cut
    long = coded_batch([0, 1], [1, 2], lengths=[6, 6])
    h = min(horizon, 6)
    w2, s2, _ = sample_budget_windows(
        TransferSet.from_batch(long, N_TASKS, None),
        np.array([1, 2]),
        budget,
        h,
        np.random.default_rng(0),
        "inside",
    )
    n_win = -(-budget // h)
    assert np.bincount(s2.numpy()).tolist() == [n_win, n_win]
    lengths = w2["valid"].sum(-1).tolist()
    assert lengths[:n_win] == [h] * (n_win - 1) + [budget - h * (n_win - 1)]
    # `steps` (the default): windows clipped to their trajectory hold at most H rows each,
    # at least ⌈budget / H⌉ windows a slot, and the budget exactly
    w3, s3, _ = sample_budget_windows(
        TransferSet.from_batch(long, N_TASKS, None),
        np.array([1, 2]),
        budget,
        h,
        np.random.default_rng(0),
    )
    rows3 = w3["valid"].sum(-1)
    assert bool((rows3 >= 1).all() and (rows3 <= h).all())
    assert (np.bincount(s3.numpy()) >= n_win).all()
    assert np.bincount(s3.numpy(), weights=rows3.numpy()).tolist() == [budget, budget]


def test_td_budget_draws_as_before():
    """H = 1: ⌈budget / 1⌉ one-step windows, the draws of the former per-slot sampling."""
    from drat_cli.transfer.windows import sample_windows

    batch = coded_batch(SOURCES, TARGETS, lengths=LENGTHS)
    ts = TransferSet.from_batch(batch, N_TASKS, None)
    slot_tasks = np.array([2, 0, 1, 3])
    a = sample_windows(ts, slot_tasks, 9, 1, np.random.default_rng(5))
    b = sample_budget_windows(ts, slot_tasks, 9, 1, np.random.default_rng(5))
    assert torch.equal(a[1], b[1]) and torch.equal(a[2], b[2])
    for k in a[0]:
        assert torch.equal(a[0][k], b[0][k]), k


@pytest.mark.parametrize("mode", ["joint", "per_dim"])
def test_paper_sigma_and_diagnostics_ignore_padding(mode):
    dyn = ensemble()
    src, tgt, obs, act, nxt, valid = transfer_set()
    zeros = [torch.where(valid[..., None], x, 0.0) for x in (obs, act, nxt)]
    junk = [garbage(x, valid) for x in (obs, act, nxt)]
    t = DRAETarget(replace(DRAEConfig(), log_ratio=mode))
    assert t.kernel == "paper"
    w0, d0 = t.dynamics_weights(src, tgt, *zeros, dyn, 0.1, valid=valid)
    w1, d1 = t.dynamics_weights(src, tgt, *junk, dyn, 0.1, valid=valid)
    assert torch.equal(w0[valid], w1[valid])
    assert bool(torch.isfinite(w1).all())
    assert d0 == d1  # σ, the clip fractions, log_ratio_mean and the quantiles
    # σ is the smallest std predicted on the valid steps alone
    tt = tgt[:, None].expand(valid.shape)
    sigma = dyn.min_std(tt[valid], obs[valid], act[valid])
    assert d0["sigma"] == pytest.approx(sigma)
    # and the diagnostics are those of the valid steps (the weights at full-length rows)
    full = valid.all(-1)
    w_full, d_full = t.dynamics_weights(
        src[full], tgt[full], obs[full], act[full], nxt[full], dyn, 0.1
    )
    assert K > 1 and d_full["sigma"] >= d0["sigma"]


def test_rho_l_ignores_padding():
    """ρ_var and its kept mask see valid steps only: garbage in padded entries of the
    windows leaves ρ_l where it was."""
    g = torch.Generator().manual_seed(3)
    b, h = 6, 5
    valid = torch.ones(b, h, dtype=torch.bool)
    valid[1, 3:] = False
    valid[4, 1:] = False
    done = torch.zeros(b, h, dtype=torch.bool)

    def windows(pad: float) -> TransferWindows:
        def f(scale=1.0):
            x = scale * torch.randn(b, h, generator=torch.Generator().manual_seed(7))
            return torch.where(valid, x, pad)

        return TransferWindows(
            reward=f(),
            done=done,
            valid=valid,
            v=f(),
            q=f(),
            v_next=f(),
            v_target_next=f(),
            log_pi=f(0.3),
            behaviour_logp=f(0.3),
            w_d=torch.where(valid, torch.rand(b, h, generator=g), pad),
            source_task=torch.zeros(b, dtype=torch.long),
            target_task=torch.ones(b, dtype=torch.long),
        )

    t = DRAETarget()
    rho = []
    for pad in (0.0, float("nan"), 1e30):
        g.manual_seed(3)
        out = t.targets(windows(pad), 0.9, 0.2)
        assert out.rho_var is not None and out.rho_var_kept is not None
        assert not bool((out.rho_var_kept & ~valid).any())
        assert bool(torch.isfinite(out.targets[valid]).all())
        rho.append(rho_l_update([out.rho_var], [out.rho_var_kept]))
        diag = {k: v for k, v in out.diagnostics.items()}
        if pad == 0.0:
            diag0 = diag
        else:
            assert diag == diag0
    assert rho[0] is not None and rho[0] == rho[1] == rho[2]
