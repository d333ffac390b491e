"""Preallocated per-task buffers: growth, ring overwrite, sampling, checkpoint round trip."""

from __future__ import annotations

import numpy as np
import torch

from drat_cli.buffers import TaskBuffers, transition_fields


def path(length: int, start: float = 0.0) -> dict[str, np.ndarray]:
    t = np.arange(length, dtype=np.float64) + start
    return {
        "obs": np.stack([t, t], -1),
        "action": np.stack([t, -t], -1),
        "pre_tanh_action": np.stack([t, -t], -1),
        "next_obs": np.stack([t + 1, t + 1], -1),
        "state": np.stack([t, t], -1),
        "next_state": np.stack([t + 1, t + 1], -1),
        "reward": t,
        "dense_reward": -t,
        "terminal": t == t[-1],
        "behaviour_logp": -0.5 * t,
    }


def make(max_size=10_000):
    return TaskBuffers(3, transition_fields(2, 2, 2), max_size)


def test_add_grow_and_view():
    buf = make()
    buf.add_path(1, path(700))
    buf.add_path(1, path(700, 1000))  # grows past the initial capacity
    assert buf.size.tolist() == [0, 1400, 0] and buf.capacity >= 1400
    view = buf.task_view(1)
    assert view["reward"][0].item() == 0 and view["reward"][700].item() == 1000
    assert buf.recent_episodes(5).tolist() == [0, 1] and buf.n_episodes == 2
    assert view["terminal"].sum().item() == 2


def test_ring_overwrites_oldest_when_full():
    buf = make(max_size=16)
    buf.add_path(0, path(10))
    buf.add_path(0, path(10, 100))
    assert buf.size[0] == 16
    view = buf.task_view(0)["reward"].tolist()
    assert view == [4, 5, 6, 7, 8, 9] + list(range(100, 110))


def test_sample_shapes_tasks_and_determinism():
    buf = make()
    buf.add_path(0, path(5))
    buf.add_path(2, path(7, 50))
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    a = buf.sample(np.array([0, 2, 2]), 64, g1)
    b = buf.sample(np.array([0, 2, 2]), 64, g2)
    assert a["obs"].shape == (3, 64, 2) and a["reward"].shape == (3, 64)
    assert torch.equal(a["reward"], b["reward"])
    assert set(a["reward"][0].tolist()) <= set(range(5))
    assert set(a["reward"][1].tolist()) <= set(range(50, 57))
    assert len(set(a["reward"][1].tolist())) == 7  # every stored transition can be drawn


def test_sample_from_empty_task_is_an_error():
    import pytest

    buf = make()
    buf.add_path(0, path(3))
    with pytest.raises(RuntimeError, match=r"empty buffers of tasks \[1\]"):
        buf.sample(np.array([0, 1]), 4, torch.Generator())


def test_clear_and_state_dict_round_trip():
    buf = make()
    buf.add_path(0, path(1500))
    buf.add_path(2, path(3))
    buf.clear(2)
    state = buf.state_dict()
    other = make()
    other.load_state_dict(state)
    assert other.size.tolist() == [1500, 0, 0]
    for name in buf.data:
        assert torch.equal(other.task_view(0)[name], buf.task_view(0)[name])
    assert other.n_episodes == buf.n_episodes == 2
    assert other.recent_episodes(10).tolist() == buf.recent_episodes(10).tolist() == [0]


def episode_of(buf: TaskBuffers, task: int, steps: list[int]) -> dict[str, np.ndarray]:
    """Fields of the given ring positions of one task, straight from the storage."""
    idx = torch.tensor(steps)
    return {name: t[task, idx].numpy() for name, t in buf.data.items()}


def test_episode_index_returns_what_the_buffer_holds():
    buf = make(max_size=2048)
    lengths = {0: [7, 3, 5], 1: [4], 2: [6, 2]}
    order = [(0, 7), (2, 6), (1, 4), (0, 3), (2, 2), (0, 5)]
    written = {0: 0, 1: 0, 2: 0}
    where = []
    for i, (task, n) in enumerate(order):
        assert buf.add_path(task, path(n, 100.0 * i)) == i
        where.append((task, list(range(written[task], written[task] + n))))
        written[task] += n
    assert sorted(n for ns in lengths.values() for n in ns) == sorted(n for _, n in order)
    ids = buf.recent_episodes(6)
    assert ids.tolist() == list(range(6))  # oldest first
    ep = buf.episodes(ids, horizon=8)
    assert ep.length.tolist() == [n for _, n in order]
    assert ep.source.tolist() == [t for t, _ in order]
    for i, (task, steps) in enumerate(where):
        n = len(steps)
        held = episode_of(buf, task, steps)
        for name in buf.data:
            np.testing.assert_array_equal(ep.data[name][i, :n], held[name], err_msg=name)
            assert not ep.data[name][i, n:].any(), name  # zero padding
        assert ep.valid[i].tolist() == [True] * n + [False] * (8 - n)
        np.testing.assert_array_equal(ep.data["reward"][i, :n], 100.0 * i + np.arange(n))
    assert buf.recent_episodes(2).tolist() == [4, 5]
    assert buf.latest_episodes(np.array([2, 0, 1]), 2).tolist() == [5, 3, 2, 4, 1]
    starts = buf.episode_start_obs(0)[:, 0].tolist()
    assert starts == [0.0, 300.0, 500.0]


def test_episodes_overwritten_by_the_ring_leave_the_index():
    buf = make(max_size=16)
    buf.add_path(0, path(6))  # episode 0: ring positions 0..5
    buf.add_path(0, path(6, 10))  # episode 1: 6..11
    buf.add_path(0, path(6, 20))  # episode 2: 12..15, 0..1 (wraps; overwrites episode 0)
    assert buf.recent_episodes(10).tolist() == [1, 2]
    ep = buf.episodes(np.array([2]), horizon=6)
    np.testing.assert_array_equal(ep.data["reward"][0], 20.0 + np.arange(6))
    buf.add_path(0, path(6, 30))  # overwrites episode 1
    assert buf.recent_episodes(10).tolist() == [2, 3]
    assert buf.episode_start_obs(0)[:, 0].tolist() == [20.0, 30.0]
    buf.clear(0)
    assert buf.recent_episodes(10).tolist() == []


def test_storage_only_for_the_tasks_given_and_gentle_growth():
    import pytest

    buf = TaskBuffers(5, transition_fields(2, 2, 2), 100_000, tasks=np.array([1, 3]))
    assert buf.data["obs"].shape[0] == 2  # rows for tasks 1 and 3 only
    buf.add_path(3, path(1500))
    buf.add_path(1, path(4, 7.0))
    assert buf.capacity == 2048  # 1024 · 1.25 rounded up to whole blocks, not a doubling
    assert buf.task_view(3)["reward"][-1].item() == 1499
    assert buf.sample(np.array([1]), 8, torch.Generator())["reward"].min().item() >= 7.0
    with pytest.raises(KeyError, match=r"tasks \[0\]"):
        buf.add_path(0, path(3))
    other = TaskBuffers(5, transition_fields(2, 2, 2), 100_000, tasks=np.array([1, 3]))
    other.load_state_dict(buf.state_dict())
    assert other.capacity == buf.capacity
    for name in buf.data:
        assert torch.equal(other.task_view(3)[name], buf.task_view(3)[name])
    with pytest.raises(ValueError, match="other tasks"):
        make().load_state_dict(buf.state_dict())


def test_an_episode_subset_samples_as_a_buffer_holding_copies_would():
    """PEARL's encoder buffers are episode ids into the replay buffers: the same random
    numbers give the same transitions as a separate buffer with copies of those paths."""
    from drat_cli.buffers import EpisodeSubset

    store, copies = make(), make()
    subset = EpisodeSubset(store)
    for i, (task, n, keep) in enumerate(
        [(0, 7, True), (2, 5, True), (0, 3, False), (0, 6, True), (2, 4, True), (1, 2, False)]
    ):
        p = path(n, 100.0 * i)
        episode = store.add_path(task, p)
        if keep:
            subset.add(task, episode, n)
            copies.add_path(task, p)
    subset.clear(2)
    copies.clear(2)
    subset.add(2, store.add_path(2, path(3, 900.0)), 3)
    copies.add_path(2, path(3, 900.0))
    assert subset.size.tolist() == copies.size.tolist() == [13, 0, 3]
    ids = np.array([0, 2, 0, 2])
    a = subset.sample(ids, 50, torch.Generator().manual_seed(4))
    b = copies.sample(ids, 50, torch.Generator().manual_seed(4))
    for name in b:
        assert torch.equal(a[name], b[name]), name
    restored = EpisodeSubset(store)
    restored.load_state_dict(subset.state_dict())
    c = restored.sample(ids, 50, torch.Generator().manual_seed(4))
    assert torch.equal(c["obs"], b["obs"])
    import pytest

    with pytest.raises(RuntimeError, match=r"empty buffers of tasks \[1\]"):
        subset.sample(np.array([1]), 2, torch.Generator())


def test_storage_grown_during_a_rollout_can_still_move_episodes():
    """A rollout runs under inference_mode; storage it grows must stay a normal tensor, or
    HFR's move (an in-place update outside inference mode) fails (ant-goal's long paths)."""
    from drat_cli.buffers import INITIAL_CAPACITY

    fields = transition_fields(2, 2, 2)
    store = TaskBuffers(3, fields, 100_000)

    def path(length):
        return {
            k: np.full((length, *shape), 0.5, dtype=bool if d == torch.bool else np.float32)
            for k, (shape, d) in fields.items()
        }

    with torch.inference_mode():
        ids = [store.add_path(0, path(INITIAL_CAPACITY // 2 + 7)) for _ in range(4)]
    assert store.capacity > INITIAL_CAPACITY and not store.data["obs"].is_inference()
    assert store.move_episodes(np.array([ids[0]]), np.array([1])) == 1
    assert int(store.size[1]) == INITIAL_CAPACITY // 2 + 7
