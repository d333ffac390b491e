"""`drat check`'s trial of a relabeler: its `select` on a small synthetic store, and the
TransferBatch it returns checked as the transfer component checks it in a run.

The store holds random walks of drat's analytic point robot (its dense or sparse family,
whichever the relabeler accepts: `check_family`), four train tasks, three trajectories
each, with the family's own rewards. A critic that answers zeros stands in for a base's
(`CriticView`: HFR's utilities, AIR's start values). A relabeler that accepts neither
family is not tried (its own family is needed to build a store of its type).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from drat_cli import discovery
from drat_cli.transfer.batch_check import batch_problems

PROBE_FAMILIES = ("sparse-point-robot", "point-robot")
N_TRAIN, PER_TASK = 4, 3


class ZeroCritic:
    """A CriticView whose every value is 0 (the trial checks shapes, not choices)."""

    discount = 0.99
    reward_scale = 1.0

    def __init__(self, obs_dim: int, action_dim: int) -> None:
        self.obs_dim, self.action_dim = obs_dim, action_dim

    def utility(self, obs, action, reward, next_obs, mask, start_obs) -> np.ndarray:
        return np.zeros(len(obs))

    def start_obs(self, task_ids: np.ndarray, n: int) -> np.ndarray:
        return np.zeros((len(task_ids), n, self.obs_dim), np.float32)

    def own_context(self, task_ids: np.ndarray, n: int) -> dict[str, np.ndarray]:
        k = len(task_ids)
        obs = np.zeros((k, n, self.obs_dim), np.float32)
        return {
            "obs": obs,
            "action": np.zeros((k, n, self.action_dim), np.float32),
            "reward": np.zeros((k, n), np.float32),
            "next_obs": obs.copy(),
        }

    def start_values(
        self, task_ids: np.ndarray, start_obs: np.ndarray, kind: str = "q"
    ) -> np.ndarray:
        return np.zeros((len(task_ids), len(start_obs)))


def probe_family(relabeler: Any) -> Any | None:
    """The first of PROBE_FAMILIES the relabeler accepts, small; None if it takes neither."""
    for name in PROBE_FAMILIES:
        cls = discovery.load("envs", name)
        family = cls(dataclasses.replace(cls.Config(), n_train_tasks=N_TRAIN, n_test_tasks=1))
        try:
            relabeler.check_family(family)
        except ValueError:
            continue
        return family
    return None


def synthetic_store(family: Any, rng: np.random.Generator) -> Any:
    """PER_TASK random walks of the point robot per train task, rewarded by `family`."""
    from drat_cli.buffers import TaskBuffers, transition_fields

    fields = transition_fields(family.obs_dim, family.state_dim, family.action_dim)
    store = TaskBuffers(len(family.tasks), fields, 10_000, tasks=family.train_ids)
    length = int(family.max_path_length)
    for _ in range(PER_TASK):
        for task in family.train_ids:
            action = rng.uniform(-1, 1, size=(length, family.action_dim)).astype(np.float32)
            start = rng.uniform(-0.5, 0.5, size=family.state_dim)
            next_state = start + np.cumsum(0.1 * action, axis=0)
            state = np.concatenate([start[None], next_state[:-1]])
            ids = np.full(length, int(task))
            store.add_path(
                int(task),
                {
                    "obs": state.astype(np.float32),
                    "action": action,
                    "pre_tanh_action": np.arctanh(np.clip(action, -0.99, 0.99)),
                    "next_obs": next_state.astype(np.float32),
                    "state": state,
                    "next_state": next_state,
                    "reward": family.reward(ids, state, action, next_state).astype(np.float32),
                    "dense_reward": family.reward(
                        ids, state, action, next_state, dense=True
                    ).astype(np.float32),
                    "terminal": np.zeros(length, bool),
                    "behaviour_logp": rng.normal(size=length).astype(np.float32),
                },
            )
    return store


def select_problems(relabeler: Any) -> list[str]:
    """What is wrong with what `relabeler.select` returns on a synthetic store."""
    family = probe_family(relabeler)
    if family is None:
        return []
    rng = np.random.default_rng(0)
    store = synthetic_store(family, rng)
    critic = ZeroCritic(family.obs_dim, family.action_dim)
    call = "`select(family, store, train_ids, rng, critic)`"
    where = f"{call} on a small synthetic store of {family.name}"
    try:
        batch = relabeler.select(family, store, family.train_ids, rng, critic)
    except Exception as exc:  # the plugin's own failure is what the check reports
        first = str(exc).strip().splitlines()
        return [f"{where} raised {type(exc).__name__}: {first[0] if first else ''}"]
    if batch is None or len(batch) == 0:
        return []
    return [
        f"{where} returned a TransferBatch drat cannot train on: {p}"
        for p in batch_problems(batch, family, family.train_ids)
    ]
