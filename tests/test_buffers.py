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
        "step": np.arange(length),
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
    assert view["traj_id"][0].item() == 0 and view["traj_id"][-1].item() == 1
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
    assert other.next_traj_id == buf.next_traj_id
