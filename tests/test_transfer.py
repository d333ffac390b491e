"""The transfer component's glue: rows land on their target task's slots and are evaluated
with that slot's z, windows stay aligned, HTR rewrites the expected share of a batch, and the
component's state goes into the checkpoint (one copy of the trajectories)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from drat_cli import checkpoint
from drat_cli.api import TaskSet, TransferBatch, TransferMode, WindowValues
from drat_cli.buffers import TaskBuffers, transition_fields
from drat_cli.envs.point_robot import SparsePointRobot, SparsePointRobotConfig
from drat_cli.plots import declared_diagnostics
from drat_cli.relabel.htr import HTRRelabel
from drat_cli.targets.importance import ISTarget
from drat_cli.targets.td import TDTarget
from drat_cli.transfer import SampleTransfer, TransferSettings, component
from drat_cli.transfer.windows import TransferSet, sample_budget_windows, sample_windows

N_TASKS, T, OBS = 4, 6, 3
FIELD_CODES = {
    "obs": 0,
    "action": 1,
    "pre_tanh_action": 2,
    "next_obs": 3,
    "reward": 4,
    "dense_reward": 5,
    "behaviour_logp": 6,
}


def code(traj: int, step: int, field: str) -> float:
    """A unique value per (trajectory, step, field): a misaligned gather shows."""
    return 1000.0 * traj + 10.0 * step + FIELD_CODES[field] / 10.0


class Family:
    """Just what the transfer component reads of a family."""

    obs_dim, state_dim, action_dim, max_path_length = OBS, OBS, 2, T
    sparse = False
    tasks = TaskSet(goals=np.zeros((N_TASKS, 0)))
    train_ids = np.arange(N_TASKS)


def coded_batch(sources, targets, lengths, terminal_at_end=False) -> TransferBatch:
    """Trajectories whose every field holds `code(traj, step, field)` (obs in its first
    entry, the trajectory id in the second)."""
    m = len(sources)
    valid = np.arange(T)[None, :] < np.asarray(lengths)[:, None]
    steps = np.broadcast_to(np.arange(T), (m, T))
    traj = np.broadcast_to(np.arange(m)[:, None], (m, T))

    def f(name, dim=None):
        x = np.where(valid, 1000.0 * traj + 10.0 * steps + FIELD_CODES[name] / 10.0, 0.0)
        if dim is None:
            return x.astype(np.float32)
        out = np.zeros((m, T, dim), dtype=np.float32)
        out[..., 0] = x
        out[..., 1] = np.where(valid, traj, 0)
        return out

    terminal = np.zeros((m, T), bool)
    if terminal_at_end:
        terminal[np.arange(m), np.asarray(lengths) - 1] = True
    return TransferBatch(
        obs=f("obs", OBS),
        action=f("action", 2),
        pre_tanh_action=f("pre_tanh_action", 2),
        next_obs=f("next_obs", OBS),
        state=np.zeros((m, T, OBS)),
        next_state=np.zeros((m, T, OBS)),
        reward=f("reward"),
        dense_reward=f("dense_reward"),
        terminal=terminal,
        behaviour_logp=f("behaviour_logp"),
        valid=valid,
        source_task=np.asarray(sources),
        target_task=np.asarray(targets),
    )


class FixedRelabeler:
    """Returns one prepared TransferBatch."""

    Config = dict
    name = "fixed"
    mode = TransferMode.TRANSFER

    def __init__(self, batch: TransferBatch) -> None:
        self.batch = batch

    def check_family(self, family):
        pass

    def select(self, family, store, train_ids, rng, critic):
        return self.batch

    def transform_batch(self, context, batch, rng, generator):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


class RecordingCritic:
    """A WindowCritic whose values are read off the latent: V = z_0, V̄(s') = z_1, Q = z_2.
    Every call is recorded with the windows it was given."""

    discount, reward_scale, reward_field = 0.5, 2.0, "reward"
    behaviour_is_policy = False

    def __init__(self) -> None:
        self.calls: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def window_values(self, obs, action, pre_tanh_action, next_obs, z, needs_critic, window=None):
        self.calls.append((obs.clone(), next_obs.clone(), z.clone()))
        b, h = obs.shape[:2]

        def col(i):
            return z[:, i : i + 1].expand(b, h).clone()

        zeros = torch.zeros(b, h)
        return WindowValues(v=col(0), q=col(2), v_next=col(0), v_target_next=col(1), log_pi=zeros)

    def infer_z(self, task_ids):
        return torch.tensor(np.asarray(task_ids), dtype=torch.float32)[:, None].repeat(1, 5)


def make_transfer(batch: TransferBatch, target) -> SampleTransfer:
    return SampleTransfer(
        FixedRelabeler(batch),
        target,
        Family(),
        TransferSettings(batch_size=12),
        torch.Generator().manual_seed(0),
    )


def empty_store() -> TaskBuffers:
    return TaskBuffers(N_TASKS, transition_fields(OBS, OBS, 2), 100)


def test_rows_land_on_the_target_tasks_slots_under_that_slots_z():
    # trajectories 0..5 with (source -> target): D_1 = {0, 3}, D_2 = {1, 4, 5}, D_3 = {2}
    sources, targets = [0, 0, 1, 2, 3, 0], [1, 2, 3, 1, 2, 2]
    batch = coded_batch(sources, targets, lengths=[6, 4, 6, 5, 6, 3])
    transfer = make_transfer(batch, TDTarget())  # single steps, td: y = 2 r + 0.5 V̄(s')
    critic, rng = RecordingCritic(), np.random.default_rng(0)
    assert transfer.prepare(empty_store(), critic, rng, torch.Generator()) == {
        "transfer/trajectories": 6.0
    }
    slot_tasks = np.array([2, 0, 1, 2, 3])  # task 0 has no D_0: its slot gets nothing
    z = torch.arange(5 * 5, dtype=torch.float32).reshape(5, 5)
    rows = transfer.critic_rows(slot_tasks, z, critic, rng)
    assert rows is not None and len(rows) == 4 * 12  # 12 single-step windows per slot with data
    assert sorted(set(rows.slot.tolist())) == [0, 2, 3, 4]
    obs, _, z_seen = critic.calls[-1]
    for k in range(len(rows)):
        slot = int(rows.slot[k])
        traj = int(rows.obs[k, 1])
        assert targets[traj] == slot_tasks[slot]  # a row of D_j on a slot of task j
        torch.testing.assert_close(z_seen[k], z[slot])  # evaluated under that slot's z
        step = round((float(rows.obs[k, 0]) - 1000.0 * traj) / 10.0)
        reward = code(traj, step, "reward")
        expected = 2.0 * reward + 0.5 * float(z[slot, 1])  # r_j scaled + γ V̄(s', z_j)
        assert float(rows.target[k]) == pytest.approx(expected, rel=1e-6)
        assert float(rows.action[k, 0]) == pytest.approx(code(traj, step, "action"))
    diag = transfer.end_iteration(critic, rng)
    assert "target/target_mean" in diag and "diag/value_error_v" in diag
    # the signed value error and its magnitude (docs/design.md, "Diagnostics")
    assert diag["diag/value_error_v"] == abs(diag["diag/value_bias_v"])
    assert diag["diag/value_bias_v"] != 0.0


def test_windows_are_aligned_step_by_step():
    """Every field of a window's step h comes from the same trajectory step start + h, the
    weights too; a one-step shift of any field breaks an equality below."""
    batch = coded_batch([0, 1, 2, 3], [1, 1, 2, 0], lengths=[6, 3, 6, 5], terminal_at_end=True)
    w_d = torch.from_numpy(batch.reward + 0.05)  # the weights carry the reward's code too
    ts = TransferSet.from_batch(batch, N_TASKS, w_d)
    slot_tasks = np.array([1, 2, 0, 1])
    win, slots, rows = sample_windows(ts, slot_tasks, 7, 4, np.random.default_rng(1))
    order = np.argsort(batch.target_task, kind="stable")
    for b in range(len(slots)):
        traj = int(order[int(rows[b])])
        assert batch.target_task[traj] == slot_tasks[int(slots[b])]
        start = round((float(win["obs"][b, 0, 0]) - 1000.0 * traj) / 10.0)
        n = int(win["valid"][b].sum())
        assert n == min(4, int(batch.valid[traj].sum()) - start)
        assert start == 0 or n == 4  # a window starts where it fits, else covers it all
        for h in range(n):
            for name in FIELD_CODES:
                value = win[name][b, h]
                value = value[0] if value.dim() else value
                assert float(value) == pytest.approx(code(traj, start + h, name)), (name, h)
            assert float(win["w_d"][b, h]) == pytest.approx(code(traj, start + h, "reward") + 0.05)
            assert int(win["obs"][b, h, 1]) == traj
            last = start + h == int(batch.valid[traj].sum()) - 1
            assert bool(win["terminal"][b, h]) == last
        assert not win["valid"][b, n:].any()


def test_a_one_step_shift_fails_the_alignment_check():
    batch = coded_batch([0], [1], lengths=[6])
    ts = TransferSet.from_batch(batch, N_TASKS, None)
    win, _, _ = sample_windows(ts, np.array([1]), 1, 4, np.random.default_rng(0))
    start = round(float(win["obs"][0, 0, 0]) / 10.0)
    shifted = torch.roll(win["next_obs"][0, :, 0], 1)
    assert float(win["next_obs"][0, 1, 0]) == pytest.approx(code(0, start + 1, "next_obs"))
    assert float(shifted[1]) != pytest.approx(code(0, start + 1, "next_obs"))


def test_recursive_targets_see_ones_for_padding_and_the_slots_z():
    """With a recursive target the windows are H steps long and every one is evaluated
    under the z of its slot; ρ_l bookkeeping happens at the end of the iteration."""
    batch = coded_batch([0, 1], [1, 0], lengths=[6, 3], terminal_at_end=True)
    target = ISTarget(replace(ISTarget.Config(), dynamics_weight="none", horizon=4))
    transfer = make_transfer(batch, target)
    critic, rng = RecordingCritic(), np.random.default_rng(0)
    transfer.prepare(empty_store(), critic, rng, torch.Generator())
    z = torch.randn(3, 5, generator=torch.Generator().manual_seed(0))
    slot_tasks = np.array([0, 1, 1])
    rows = transfer.critic_rows(slot_tasks, z, critic, rng)
    assert rows is not None
    obs, _, z_seen = critic.calls[-1]
    assert obs.shape[1] == 4  # H = 4 windows
    # 12 valid rows per slot: 3 full windows on task 1's slots (trajectory of 6 steps),
    # 4 on task 0's (its trajectory has 3 steps, padding is not a row): 3 + 3 + 3 + 3
    assert np.bincount(rows.slot.numpy(), minlength=3).tolist() == [12, 12, 12]
    # windows come grouped by slot, each under its slot's z (a window clipped at either
    # end of its trajectory holds fewer rows, so the counts per slot vary: at least 3)
    slot_of_window = (z_seen[:, None, :] == z[None, :, :]).all(-1).int().argmax(-1)
    torch.testing.assert_close(z_seen, z[slot_of_window])
    assert slot_of_window.diff().ge(0).all() and set(slot_of_window.tolist()) == {0, 1, 2}
    assert (np.bincount(slot_of_window.numpy()) >= [3, 3, 3]).all()
    out = transfer.end_iteration(critic, rng)
    assert out["target/rho_var_count"] >= 0 and out["target/rho_l"] == transfer.rho_l


def test_htr_transform_replaces_the_expected_share_with_recomputed_rewards():
    family = SparsePointRobot(SparsePointRobotConfig(n_train_tasks=4, n_test_tasks=1))
    store = TaskBuffers(5, transition_fields(2, 2, 2), 10_000)
    rng = np.random.default_rng(0)
    for i in range(12):
        n = int(rng.integers(5, family.max_path_length + 1))
        ns = np.cumsum(0.1 * rng.uniform(-1, 1, size=(n, 2)), axis=0)
        s = np.concatenate([np.zeros((1, 2)), ns[:-1]])
        act = rng.uniform(-1, 1, size=(n, 2))
        store.add_path(
            i % 4,
            {
                "obs": s,
                "action": act,
                "pre_tanh_action": act,
                "next_obs": ns,
                "state": s,
                "next_state": ns,
                "reward": np.zeros(n),
                "dense_reward": np.zeros(n),
                "terminal": np.zeros(n, bool),
                "behaviour_logp": rng.normal(size=n),
            },
        )
    prob = 0.3
    htr = HTRRelabel(replace(HTRRelabel.Config(), relabel_prob=prob, pool_size=8))
    pool = htr.select(family, store, family.train_ids, np.random.default_rng(1), None)
    assert pool is not None and (pool.target_task == -1).all()

    n_slots, n_ctx, n_rl = 400, 5, 7
    context = {
        "obs": torch.full((n_slots, n_ctx, 2), -9.0),
        "action": torch.full((n_slots, n_ctx, 2), -9.0),
        "reward": torch.full((n_slots, n_ctx), -9.0),
        "next_obs": torch.full((n_slots, n_ctx, 2), -9.0),
    }
    batch = {
        "obs": torch.full((n_slots, n_rl, 2), -9.0),
        "action": torch.full((n_slots, n_rl, 2), -9.0),
        "reward": torch.full((n_slots, n_rl), -9.0),
        "next_obs": torch.full((n_slots, n_rl, 2), -9.0),
        "terminal": torch.ones((n_slots, n_rl), dtype=torch.bool),
    }
    expected = np.flatnonzero(np.random.default_rng(7).random(n_slots) < prob)
    htr.transform_batch(context, batch, np.random.default_rng(7), torch.Generator())
    changed = np.flatnonzero((batch["obs"] != -9.0).any(-1).any(-1).numpy())
    changed_ctx = np.flatnonzero((context["obs"] != -9.0).any(-1).any(-1).numpy())
    np.testing.assert_array_equal(changed, expected)  # exactly the slots the coin chose
    np.testing.assert_array_equal(changed_ctx, expected)
    assert abs(len(expected) / n_slots - prob) < 0.07
    # every rewritten entry is a step of one pool episode with its hindsight reward
    for fields in (context, batch):
        for slot in expected[:40]:
            for i in range(fields["obs"].shape[1]):
                o, a = fields["obs"][slot, i].numpy(), fields["action"][slot, i].numpy()
                hits = np.argwhere(
                    (np.abs(pool.obs - o).sum(-1) == 0) & (np.abs(pool.action - a).sum(-1) == 0)
                )
                assert len(hits), (slot, i)
                e, t = hits[0]
                assert pool.valid[e, t]
                want = family.reward_for_goals(
                    pool.goal[e], pool.state[e, t], pool.action[e, t], pool.next_state[e, t]
                )
                assert float(fields["reward"][slot, i]) == pytest.approx(float(want), abs=1e-6)
                np.testing.assert_array_equal(fields["next_obs"][slot, i], pool.next_obs[e, t])
    for slot in expected[:40]:  # one episode per slot, the same for context and RL batch
        episodes = set()
        for fields in (context, batch):
            for i in range(fields["obs"].shape[1]):
                o, a = fields["obs"][slot, i].numpy(), fields["action"][slot, i].numpy()
                match = (np.abs(pool.obs - o).sum(-1) == 0) & (np.abs(pool.action - a).sum(-1) == 0)
                episodes |= {int(e) for e, _ in np.argwhere(match)}
        assert len(episodes) == 1, (slot, episodes)
    untouched = np.setdiff1d(np.arange(n_slots), expected)
    assert (batch["reward"][untouched] == -9.0).all() and batch["terminal"][untouched].all()


def test_checkpoint_holds_the_transfer_state_and_one_copy_of_the_trajectories(cli, tmp_path):
    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        "point-robot",
        "--method",
        "drat",
        "--preset",
        "smoke",
        "--run-dir",
        run,
        "--quiet",
        expect=0,
    )
    payload = checkpoint.load(run / "checkpoints" / "latest.pt")
    transfer = payload["base"]["transfer"]
    assert {"relabeler", "target", "rho_l", "dynamics", "dynamics_optim"} <= set(transfer)
    # AIR's pool holds episode ids only (the trajectories stay in the replay buffers), and
    # the id of the next trajectory that is not yet a candidate
    rel = transfer["relabeler"]
    assert set(rel) == {"seen", "pool_episode", "pool_target"}
    assert rel["seen"] == payload["base"]["replay"]["n_episodes"]
    assert rel["pool_episode"].dtype == rel["pool_target"].dtype == torch.int64
    assert 0 < len(rel["pool_episode"]) == len(rel["pool_target"])
    assert "relabeler" not in payload and "target" not in payload
    replay = payload["base"]["replay"]
    assert set(replay["data"]) == set(transition_fields(1, 1, 1))
    assert len(replay["episodes"]["seq"]) == replay["n_episodes"] > 0
    # what the components declare for plots is what the run writes (no dead keys)
    columns = (run / "progress.csv").read_text().splitlines()[0].split(",")
    declared = declared_diagnostics(run)
    assert "target/v_est_std" in declared and "diag/value_error_dr" in declared
    assert set(declared) <= set(columns), set(declared) - set(columns)
    assert {"grad/qf_norm", "grad/policy_norm", "loss/qf"} <= set(columns)


def dynamics_store(n_steps: int = 60) -> TaskBuffers:
    """Each task's replay data: a few trajectories of s' = s + a-dependent drift."""
    store = TaskBuffers(N_TASKS, transition_fields(OBS, OBS, 2), 1000)
    rng = np.random.default_rng(0)
    for k in range(N_TASKS):
        for _ in range(n_steps // 20):
            obs = rng.normal(size=(20, OBS)).astype(np.float32)
            act = rng.uniform(-1, 1, size=(20, 2)).astype(np.float32)
            nxt = obs + 0.1 * (k + 1) * act[:, :1] + 0.01 * rng.normal(size=(20, OBS))
            path = {
                "obs": obs,
                "action": act,
                "pre_tanh_action": act,
                "next_obs": nxt.astype(np.float32),
                "state": obs.astype(np.float64),
                "next_state": nxt,
                "reward": np.zeros(20, np.float32),
                "dense_reward": np.zeros(20, np.float32),
                "terminal": np.zeros(20, bool),
                "behaviour_logp": np.zeros(20, np.float32),
            }
            store.add_path(k, path)
    return store


@pytest.mark.parametrize("patience", [0, 2])
def test_fit_dynamics_reports_both_nlls_and_honours_patience(patience):
    settings = TransferSettings(
        dynamics_hidden=(16,),
        dynamics_train_steps=200,
        dynamics_batch_size=16,
        dynamics_eval_every=5,
        dynamics_patience=patience,
    )
    transfer = SampleTransfer(
        FixedRelabeler(coded_batch([0], [1], [6])),
        ISTarget(),
        Family(),
        settings,
        torch.Generator().manual_seed(0),
    )
    assert transfer.dynamics is not None
    store = dynamics_store()
    out = transfer.fit_dynamics(store, torch.Generator().manual_seed(1))
    assert {f"dynamics/{k}" for k in component.DYNAMICS_METRICS} <= set(out)
    # nll_train: the model's NLL on the training split's newest transitions (here all 54)
    views = [store.task_view(k, ("obs", "action", "next_obs")) for k in range(N_TASKS)]
    train = [[v[key][:54] for v in views] for key in ("obs", "action", "next_obs")]
    nll = transfer.dynamics.heldout_nll(*train)
    assert out["dynamics/nll_train"] == pytest.approx(float(nll.mean()), rel=1e-6)
    held = [[v[key][54:] for v in views] for key in ("obs", "action", "next_obs")]
    heldout = transfer.dynamics.heldout_nll(*held)
    assert out["dynamics/heldout_nll_mean"] == pytest.approx(float(heldout.mean()), rel=1e-6)
    assert out["dynamics/heldout_nll_worst"] == pytest.approx(float(heldout.max()), rel=1e-6)
    if patience == 0:
        assert out["dynamics/steps"] == 200 and out["dynamics/frac_members_stopped_early"] == 0
    else:
        assert out["dynamics/steps"] <= 200 and out["dynamics/steps"] % 5 == 0


# -- equal step coverage (docs/design.md): every step index equally likely a transferred row
def long_store(n_traj: int = 12, length: int = 50, n_tasks: int = 3) -> TransferSet:
    """`n_traj` trajectories of `length` steps spread over targets 0..n_tasks-1."""
    zeros = np.zeros((n_traj, length), np.float32)
    vec = np.zeros((n_traj, length, 2), np.float32)
    batch = TransferBatch(
        obs=vec,
        action=vec,
        pre_tanh_action=vec,
        next_obs=vec,
        state=vec,
        next_state=vec,
        reward=zeros,
        dense_reward=zeros,
        terminal=np.zeros((n_traj, length), bool),
        behaviour_logp=zeros,
        valid=np.ones((n_traj, length), bool),
        source_task=np.full(n_traj, n_tasks),
        target_task=np.arange(n_traj) % n_tasks,
    )
    return TransferSet.from_batch(batch, n_tasks + 1, None)


def coverage(starts: str, horizon: int, budget: int = 32, draws: int = 40, seed: int = 0):
    """Share of each target's transferred rows on steps 0–9, …, 40–49 (`[targets, 5]`) and
    the rows each slot got, over `draws` meta-batches of 300 slots (100 per target)."""
    ts = long_store()
    slot_tasks = np.repeat(np.arange(3), 100)
    rng = np.random.default_rng(seed)
    hist = np.zeros((3, 5))
    for _ in range(draws):
        win, slots, _ = sample_budget_windows(ts, slot_tasks, budget, horizon, rng, starts)
        valid = win["valid"].numpy()
        per_slot = np.bincount(slots.numpy(), weights=valid.sum(-1), minlength=len(slot_tasks))
        assert (per_slot == budget).all()  # the equal row budget, whatever the sampler
        task = slot_tasks[slots.numpy()][:, None].repeat(valid.shape[1], 1)[valid]
        np.add.at(hist, (task, win["step"].numpy()[valid] // 10), 1)
    return hist / hist.sum(1, keepdims=True)


# within 2 points of 20 % per 10-step bin, for 128,000 rows a target (the seeded draws here
# stay within 0.6 points; `inside` misses by 14 points at H = 20)
COVERAGE_TOLERANCE = 0.02


@pytest.mark.parametrize("horizon", [1, 20], ids=["td", "H20"])
def test_every_step_index_is_equally_likely_a_transferred_row_for_every_target(horizon):
    share = coverage("steps", horizon)
    assert np.abs(share - 0.2).max() < COVERAGE_TOLERANCE, share.round(3)


def test_windows_that_fit_inside_their_trajectory_under_cover_its_ends():
    """The sampler before (`inside`, drat-paper's): at H = 20 with windows [20, 12], steps
    40–49 hold about 6 % of the rows and steps 0–9 about 11 %; TD's single steps are even."""
    share = coverage("inside", 20)
    assert (share[:, 4] < 0.08).all() and (share[:, 0] < 0.13).all(), share.round(3)
    assert np.abs(coverage("inside", 1, draws=10) - 0.2).max() < COVERAGE_TOLERANCE


def test_single_step_windows_draw_the_same_rows_as_before():
    """TD (H = 1): the new starts are the old ones draw for draw (its numbers are unchanged)."""
    ts = long_store()
    slot_tasks = np.array([0, 1, 2, 1])
    a = sample_budget_windows(ts, slot_tasks, 16, 1, np.random.default_rng(3), "steps")
    b = sample_budget_windows(ts, slot_tasks, 16, 1, np.random.default_rng(3), "inside")
    for x, y in zip(a[1:], b[1:], strict=True):
        assert torch.equal(x, y)
    assert a[0].keys() == b[0].keys() and all(torch.equal(a[0][k], b[0][k]) for k in a[0])
