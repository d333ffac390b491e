"""What the bases share: their random streams, their evaluations' tasks, generator and
result, and the check of a relabeler against what a base can give it.

pearl, maml and mql use these (and the example plugin's `sac` base, through the public
API, `drat_cli.plugin`); each draws from its streams exactly as it did with its own copy.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from typing import Any

import numpy as np
import torch

from drat_cli.api import Relabeler, TaskFamily, TransferMode, optional_member


# -- random streams ---------------------------------------------------------------------
def random_streams(seed: int) -> tuple[np.random.Generator, torch.Generator]:
    """A base's two random streams from `run.seed`: `np.random.default_rng(seed)` and a
    CPU `torch.Generator` seeded alike; `torch.manual_seed(seed)` first, which the
    networks' initialisation draws from. Every random number of training comes from these."""
    torch.manual_seed(seed)
    return np.random.default_rng(seed), torch.Generator().manual_seed(seed)


def streams_state(rng: np.random.Generator, gen: torch.Generator) -> dict[str, Any]:
    """The two streams' states, as a base's `state_dict` holds them (`rng`, `gen`)."""
    return {"rng": rng.bit_generator.state, "gen": gen.get_state()}


def load_streams_state(
    state: dict[str, Any], rng: np.random.Generator, gen: torch.Generator
) -> None:
    """Put the streams back where `streams_state` found them (`state` may hold more)."""
    rng.bit_generator.state = state["rng"]
    gen.set_state(state["gen"])


# -- evaluation -------------------------------------------------------------------------
def evaluation_tasks(family: TaskFamily, split: str, rng: np.random.Generator) -> np.ndarray:
    """The tasks an evaluation of `split` runs on: every test task, or as many train tasks
    as there are test tasks, drawn without replacement (oyster's `_do_eval` protocol)."""
    if split == "test":
        return np.asarray(family.test_ids)
    if split == "train":
        n = min(len(family.test_ids), len(family.train_ids))
        return rng.choice(family.train_ids, size=n, replace=False)
    raise ValueError(f"unknown task split {split!r}; valid splits: train, test.")


def evaluation_generator(rng: np.random.Generator) -> torch.Generator:
    """The CPU `torch.Generator` an evaluation samples from, seeded by one draw of its
    `rng` (after `evaluation_tasks`), so that it never touches the training streams."""
    return torch.Generator().manual_seed(int(rng.integers(2**62)))


def evaluation_result(
    split: str, task_ids: Sequence[int] | np.ndarray, per_task: np.ndarray, **extra: Any
) -> dict[str, Any]:
    """What `Base.evaluate` returns: `split`, `task_ids`, the return per task `per_task`,
    their `mean` and `std`, then a base's own entries (`returns`, `pre_per_task`, ...)."""
    per_task = np.asarray(per_task)
    return {
        "split": split,
        "task_ids": [int(t) for t in task_ids],
        "per_task": [float(x) for x in per_task],
        "mean": float(per_task.mean()),
        "std": float(per_task.std()),
        **extra,
    }


# -- relabelers -------------------------------------------------------------------------
def refuse_relabeler(
    relabeler: Relabeler,
    base: str,
    modes: Collection[TransferMode],
    q_critic: bool,
    why: str,
    valid: Sequence[str],
    advice: str,
) -> None:
    """Refuse (ValueError) a relabeler the base `base` cannot serve: one whose `mode` is
    not among `modes`, or that `needs_q_critic` (Relabeler) where the base has none
    (`q_critic`). The message says `why`, the relabelers that run on the base (`valid`)
    and `advice` (what to run instead)."""
    mode = TransferMode(relabeler.mode)
    needs_q = bool(optional_member(relabeler, Relabeler, "needs_q_critic"))
    if mode in modes and (q_critic or not needs_q):
        return
    raise ValueError(
        f"relabeler {relabeler.name!r} cannot run on the {base} base: {why} (mode "
        f"{mode.value!r}). Valid relabelers for --base {base}: {', '.join(valid)}{advice}"
    )
