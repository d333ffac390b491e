"""HFR's moves (`relabel.move=true`): relabelled trajectories move between tasks in the store.

On hand-built buffers: `TaskBuffers.move_episodes` and the encoder buffers (`EpisodeSubset`)
that follow it, sampling after a move, the ring, checkpoints; then HFR through
`SampleTransfer.prepare`, with `relabel.move=false` leaving the buffers untouched.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from test_relabelers import StubCritic, point_robot, walk_path

from drat_cli.api import TransferMode
from drat_cli.buffers import EpisodeSubset, TaskBuffers, transition_fields
from drat_cli.relabel.hfr import KEPT, HFRRelabel
from drat_cli.targets.td import TDTarget
from drat_cli.transfer import SampleTransfer, TransferSettings

FIELDS = transition_fields(obs_dim=2, state_dim=2, action_dim=1)


def marked_path(mark: int, length: int) -> dict[str, np.ndarray]:
    """A path whose step t has obs[0] = mark + t, reward mark + t and other fields derived from
    it, so that every sampled row names its path and step."""
    t = np.arange(length, dtype=np.float64)
    x = mark + t
    return {
        "obs": np.stack([x, -x], 1).astype(np.float32),
        "action": (x[:, None] / 1000).astype(np.float32),
        "pre_tanh_action": (x[:, None] / 999).astype(np.float32),
        "next_obs": np.stack([x + 0.5, -x], 1).astype(np.float32),
        "state": np.stack([x, x / 3], 1),
        "next_state": np.stack([x + 0.5, x / 3], 1),
        "reward": x.astype(np.float32),
        "dense_reward": (-x).astype(np.float32),
        "terminal": t == length - 1,
        "behaviour_logp": (x / 7).astype(np.float32),
    }


def store_of(paths: list[tuple[int, int, int]], max_size: int = 10_000) -> TaskBuffers:
    """Buffers for tasks 0..3 holding `(task, mark, length)` paths in this order."""
    store = TaskBuffers(4, FIELDS, max_size)
    for task, mark, length in paths:
        store.add_path(task, marked_path(mark, length))
    return store


def marks(batch: dict[str, torch.Tensor]) -> np.ndarray:
    """The path mark of every sampled row (marks are multiples of 100, paths < 100 steps)."""
    return (batch["obs"][..., 0].numpy() // 100 * 100).astype(np.int64)


PATHS = [(0, 100, 5), (1, 200, 4), (0, 300, 6), (2, 400, 3), (0, 500, 4)]  # ids 0..4


def test_a_move_appends_to_the_new_task_and_cuts_the_old_stream():
    store = store_of(PATHS)
    new_reward = np.arange(10, dtype=np.float32)[None] + 0.25  # [1, T]: T ≥ length, padded
    moved = store.move_episodes(
        np.array([2]), np.array([3]), {"reward": new_reward, "dense_reward": -new_reward}
    )
    assert moved == 1
    # task 0's stream is as if episode 2 had never been added to it
    view = store.task_view(0)
    want = np.concatenate([np.arange(100, 105), np.arange(500, 504)])
    np.testing.assert_array_equal(view["obs"][:, 0].numpy(), want)
    np.testing.assert_array_equal(view["reward"].numpy(), want)
    assert store.size[0] == store.written[0] == 9
    # task 3 holds it: rewards replaced, every other field exactly as collected
    ep = store.episodes(np.array([2]), horizon=6)
    assert ep.source.tolist() == [3] and ep.length.tolist() == [6]
    np.testing.assert_array_equal(ep.data["reward"][0], np.arange(6, dtype=np.float32) + 0.25)
    np.testing.assert_array_equal(ep.data["dense_reward"][0], -np.arange(6) - 0.25)
    original = marked_path(300, 6)
    for name in ("obs", "action", "pre_tanh_action", "next_obs", "state", "next_state"):
        np.testing.assert_array_equal(ep.data[name][0], original[name], err_msg=name)
    np.testing.assert_array_equal(ep.data["terminal"][0], original["terminal"])
    np.testing.assert_array_equal(ep.data["behaviour_logp"][0], original["behaviour_logp"])
    # the index: ids and arrival order unchanged, the later episode of task 0 moved back
    assert store.recent_episodes(10).tolist() == [0, 1, 2, 3, 4]
    assert store.latest_episodes(np.array([0]), 5).tolist() == [4, 0]
    assert store.latest_episodes(np.array([3]), 5).tolist() == [2]
    np.testing.assert_array_equal(store.episodes(np.array([4]), 4).data["obs"][0, :, 0], want[5:])
    np.testing.assert_array_equal(store.episode_start_obs(0)[:, 0].numpy(), [100, 500])
    np.testing.assert_array_equal(store.episode_start_obs(3)[:, 0].numpy(), [300])
    # the next path of task 0 follows on where the stream now ends
    store.add_path(0, marked_path(600, 2))
    np.testing.assert_array_equal(store.task_view(0)["obs"][:, 0].numpy()[-3:], [503, 600, 601])
    assert store.latest_episodes(np.array([0]), 1).tolist() == [5]


def test_sampling_never_returns_a_moved_episode_for_its_old_task():
    store = store_of(PATHS)
    store.move_episodes(np.array([2]), np.array([1]))
    gen = torch.Generator().manual_seed(0)
    got = store.sample(np.array([0, 0, 1, 1]), 5000, gen)
    old, new = marks(got)[:2], marks(got)[2:]
    assert set(old.ravel().tolist()) == {100, 500}  # both remaining episodes, never 300
    assert set(new.ravel().tolist()) == {200, 300}
    assert set(got["obs"][:2, :, 0].numpy().ravel().tolist()) == {
        *range(100, 105),
        *range(500, 504),
    }
    # uniform over the valid transitions: 5 of episode 0 and 4 of episode 4
    assert abs(np.mean(old == 100) - 5 / 9) < 0.02


def test_moving_to_its_own_task_or_nothing_changes_nothing():
    store = store_of(PATHS)
    before = store.state_dict()
    assert store.move_episodes(np.array([0, 3]), np.array([0, 2])) == 0
    assert store.move_episodes(np.array([], dtype=np.int64), np.array([], dtype=np.int64)) == 0
    after = store.state_dict()
    for name in before["data"]:
        assert torch.equal(before["data"][name], after["data"][name])
    for key in ("size", "ptr", "written"):
        assert torch.equal(before[key], after[key])
    with pytest.raises(KeyError):
        store.move_episodes(np.array([9]), np.array([1]))
    with pytest.raises(ValueError, match="once"):
        store.move_episodes(np.array([1, 1]), np.array([2, 3]))


def test_a_move_out_of_a_full_ring_leaves_the_valid_rows_contiguous():
    # max_size 12: task 0 holds 5 + 4 + 6 = 15 steps, so its first 3 are overwritten
    store = store_of([(0, 100, 5), (0, 200, 4), (0, 300, 6), (1, 400, 3)], max_size=12)
    assert store.size[0] == 12 and store.ptr[0] == 3
    assert store.recent_episodes(10).tolist() == [1, 2, 3]  # episode 0 is no longer whole
    with pytest.raises(KeyError, match="overwritten"):
        store.move_episodes(np.array([0]), np.array([1]))
    store.move_episodes(np.array([1]), np.array([2]))  # the oldest whole one, mid-ring
    want = [103, 104, *range(300, 306)]
    np.testing.assert_array_equal(store.task_view(0)["obs"][:, 0].numpy(), want)
    assert store.size[0] == 8 and store.written[0] == 11
    got = store.sample(np.array([0]), 4000, torch.Generator().manual_seed(1))
    assert sorted(set(got["obs"][0, :, 0].numpy().tolist())) == want
    np.testing.assert_array_equal(store.episodes(np.array([2]), 6).data["obs"][0, :, 0], want[2:])
    # new data fill the gap first, then overwrite the oldest
    store.add_path(0, marked_path(500, 5))
    want = [104, *range(300, 306), *range(500, 505)]
    np.testing.assert_array_equal(store.task_view(0)["obs"][:, 0].numpy(), want)
    assert store.size[0] == 12
    assert store.recent_episodes(10).tolist() == [1, 2, 3, 4]


def test_a_cut_ring_saves_and_loads_all_its_rows():
    # 19 steps in a ring of 12: valid stream positions 7..18; moving the newest episode
    # (15..18) leaves 7..14, storage rows 7..11 and 0..2, with the write pointer at 3
    store = store_of([(0, 100, 5), (0, 200, 4), (0, 300, 6), (0, 400, 4)], max_size=12)
    store.move_episodes(np.array([3]), np.array([1]))
    assert (store.written[0], store.size[0], store.ptr[0]) == (15, 8, 3)
    other = TaskBuffers(4, FIELDS, 12)
    other.load_state_dict(store.state_dict())
    want = [202, 203, *range(300, 306)]
    np.testing.assert_array_equal(other.task_view(0)["obs"][:, 0].numpy(), want)
    a = store.sample(np.array([0, 1]), 300, torch.Generator().manual_seed(2))
    b = other.sample(np.array([0, 1]), 300, torch.Generator().manual_seed(2))
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert sorted(set(a["obs"][0, :, 0].numpy().tolist())) == want


def test_encoder_buffers_follow_a_move():
    store = store_of(PATHS)
    enc = EpisodeSubset(store)
    for episode, (task, _, length) in enumerate(PATHS):
        if episode != 4:  # episode 4 came from a phase that feeds only the replay buffer
            enc.add(task, episode, length)
    store.move_episodes(np.array([2, 4]), np.array([3, 3]))
    assert enc.episodes == {0: [0], 1: [1], 2: [3], 3: [2]}  # 4 was not encoder data
    assert enc.size.tolist() == [5, 4, 3, 6]
    gen = torch.Generator().manual_seed(3)
    got = enc.sample(np.array([0, 3]), 3000, gen)
    assert set(marks(got)[0].tolist()) == {100}
    assert set(marks(got)[1].tolist()) == {300}
    # rows of task 3 are the moved episode's with task 3's (here: the stored) fields
    np.testing.assert_array_equal(got["obs"][1, :, 0].numpy() - 300, got["reward"][1].numpy() - 300)
    # as a buffer holding these episodes would sample them
    again = TaskBuffers(4, FIELDS, 10_000)
    for task, mark, length in [(0, 100, 5), (1, 200, 4), (2, 400, 3), (3, 300, 6)]:
        again.add_path(task, marked_path(mark, length))
    want = again.sample(np.array([0, 3]), 3000, torch.Generator().manual_seed(3))
    for name in want:
        assert torch.equal(got[name], want[name]), name
    # a checkpoint of both keeps it
    store2 = TaskBuffers(4, FIELDS, 10_000)
    store2.load_state_dict(store.state_dict())
    enc2 = EpisodeSubset(store2)
    enc2.load_state_dict(enc.state_dict())
    assert enc2.episodes == enc.episodes and enc2.size.tolist() == enc.size.tolist()
    same = enc2.sample(np.array([0, 3]), 3000, torch.Generator().manual_seed(3))
    for name in same:
        assert torch.equal(same[name], got[name]), name


def test_a_task_whose_every_new_encoder_episode_moves_keeps_its_earlier_context():
    store = store_of([(0, 100, 5), (0, 200, 4)])
    enc = EpisodeSubset(store)
    enc.add(0, 0, 5)
    enc.clear(0)  # a new iteration: task 0 sampled again
    enc.add(0, 1, 4)
    buf = io.BytesIO()
    torch.save(enc.state_dict(), buf)  # the earlier context survives a checkpoint
    buf.seek(0)
    enc_loaded = EpisodeSubset(store)
    enc_loaded.load_state_dict(torch.load(buf, weights_only=True))
    store.move_episodes(np.array([1]), np.array([2]))
    assert enc.episodes == {0: [0], 2: [1]} and enc.size.tolist() == [5, 0, 4, 0]
    assert enc_loaded.episodes == enc.episodes
    # a task a move of the same call refills does not go back
    store.add_path(1, marked_path(300, 3))
    enc.add(1, 2, 3)
    enc.clear(1)
    enc.add(1, 2, 3)
    store.add_path(0, marked_path(400, 2))
    enc.add(0, 3, 2)
    store.move_episodes(np.array([2, 3]), np.array([0, 1]))
    assert enc.episodes == {0: [0, 2], 2: [1], 1: [3]}


# -- HFR through the transfer component -------------------------------------------------
def hfr_setup(move: bool, seed: int = 0):
    family = point_robot(n_train=4)
    rng = np.random.default_rng(seed)
    fields = transition_fields(family.obs_dim, family.state_dim, family.action_dim)
    store = TaskBuffers(len(family.tasks), fields, 10_000, tasks=family.train_ids)
    enc = EpisodeSubset(store)
    rel = HFRRelabel(HFRRelabel.Config(original_prob=0.0, move=move))
    transfer = SampleTransfer(
        rel, TDTarget(), family, TransferSettings(), generator=torch.Generator().manual_seed(0)
    )
    for task in family.train_ids:  # the initial collection
        path = walk_path(family, rng)
        enc.add(int(task), store.add_path(int(task), path), len(path["obs"]))
    transfer.initial_collection_done(store)
    for _ in range(6):  # one iteration's data: encoder data, then a replay-only path
        for task in family.train_ids:
            path = walk_path(family, rng)
            episode = store.add_path(int(task), path)
            if episode % 2 == 0:
                enc.add(int(task), episode, len(path["obs"]))
    return family, store, enc, rel, transfer, rng


def test_hfr_moves_its_decisions_into_the_new_tasks_buffers():
    family, store, enc, rel, transfer, rng = hfr_setup(move=True)
    assert rel.mode is TransferMode.MOVE and transfer.dynamics is None
    before = {e: (t, enc.episodes[t].copy()) for t in enc.episodes for e in enc.episodes[t]}
    ids = store.recent_episodes(100)
    old = store.episodes(ids, family.max_path_length)
    out = transfer.prepare(store, StubCritic(), rng, torch.Generator().manual_seed(1))
    assert transfer.transfer_set is None
    assert transfer.critic_rows(np.array([0, 1]), torch.zeros(2, 5), None, rng) is None
    new = store.episodes(ids, family.max_path_length)
    decision = rel.decision[ids % rel.window]
    initial = ids < 4
    moved = ~initial & (decision != old.source)
    assert out["transfer/trajectories"] == moved.sum() > 5
    assert set(out) == {"transfer/trajectories"}  # no p_ψ, no transferred rows: nothing else
    assert (decision[initial] != old.source[initial]).any()  # decided, but never moved
    np.testing.assert_array_equal(new.source, np.where(moved, decision, old.source))
    for m in np.flatnonzero(moved):
        v = new.valid[m]
        args = (new.data["state"][m, v], new.data["action"][m, v], new.data["next_state"][m, v])
        want = family.reward(np.array(decision[m]), *args).astype(np.float32)
        np.testing.assert_array_equal(new.data["reward"][m, v], want)
        np.testing.assert_array_equal(new.data["dense_reward"][m, v], want)  # dense family
        for name in ("obs", "action", "state", "next_state", "behaviour_logp", "terminal"):
            np.testing.assert_array_equal(new.data[name][m], old.data[name][m], err_msg=name)
        # encoder membership moved with it
        e = int(ids[m])
        was_encoder = e in before
        assert (e in enc.episodes.get(int(decision[m]), [])) == was_encoder
        assert e not in enc.episodes.get(int(old.source[m]), [])
    for m in np.flatnonzero(~moved):
        np.testing.assert_array_equal(new.data["reward"][m], old.data["reward"][m])
    # each task's sampling returns exactly the rows of the trajectories it now holds
    gen = torch.Generator().manual_seed(2)
    rows = store.sample(family.train_ids, 5000, gen, names=("behaviour_logp",))
    context = enc.sample(family.train_ids, 5000, gen, names=("behaviour_logp",))
    logp = old.data["behaviour_logp"]  # distinct normal draws: they name the rows

    def logps(sel: np.ndarray) -> set[float]:
        return set(logp[sel][old.valid[sel]].tolist())

    for k, task in enumerate(family.train_ids):
        held = new.source == task
        in_enc = np.isin(ids, enc.episodes.get(int(task), []))
        assert set(rows["behaviour_logp"][k].numpy().tolist()) == logps(held)
        assert set(context["behaviour_logp"][k].numpy().tolist()) == logps(in_enc)
        assert not logps(in_enc) & logps(~held)  # context only from the task's own data
        assert not logps(held) & logps((old.source == task) & moved)  # nothing that left
    # decided once: the next prepare moves nothing, and a new trajectory is decided alone
    critic = StubCritic()
    again = transfer.prepare(store, critic, rng, torch.Generator().manual_seed(1))
    assert again["transfer/trajectories"] == 0 and critic.utility_calls == []
    np.testing.assert_array_equal(store.episodes(ids, family.max_path_length).source, new.source)
    store.add_path(1, walk_path(family, rng))
    critic = StubCritic()
    transfer.prepare(store, critic, rng, torch.Generator().manual_seed(1))
    assert sum(critic.utility_calls) == 4 * 20 + 1 * 4  # log Z rows and one trajectory


def test_hfr_move_false_leaves_the_buffers_untouched_and_transfers_rows():
    family, store, enc, rel, transfer, rng = hfr_setup(move=False)
    assert rel.mode is TransferMode.TRANSFER
    before, enc_before = store.state_dict(), enc.state_dict()
    out = transfer.prepare(store, StubCritic(), rng, torch.Generator().manual_seed(1))
    after, enc_after = store.state_dict(), enc.state_dict()
    for name in before["data"]:
        assert torch.equal(before["data"][name], after["data"][name]), name
    for key in ("size", "ptr", "written"):
        assert torch.equal(before[key], after[key])
    for key in before["episodes"]:
        assert torch.equal(before["episodes"][key], after["episodes"][key])
    assert enc_before["tasks"].tolist() == enc_after["tasks"].tolist()
    assert [e.tolist() for e in enc_before["episodes"]] == [
        e.tolist() for e in enc_after["episodes"]
    ]
    ids = store.recent_episodes(100)
    d = rel.decision[ids % rel.window]
    src = store.episodes(ids, family.max_path_length).source
    assert KEPT not in d  # original_prob 0
    assert transfer.transfer_set is not None
    assert out["transfer/trajectories"] == len(transfer.transfer_set) == (d != src).sum() > 5


def test_hfr_move_is_a_checked_config_key():
    with pytest.raises(ValueError, match="relabel.move"):
        HFRRelabel(HFRRelabel.Config(move="yes"))  # type: ignore[arg-type]
    assert HFRRelabel.Config.RANGES["move"] == "{True, False}"
