"""Meta-RL bases (pearl, maml, mql) and what they share."""

from __future__ import annotations

import numpy as np

from drat_cli.api import TaskFamily


def evaluation_tasks(family: TaskFamily, split: str, rng: np.random.Generator) -> np.ndarray:
    """The tasks an evaluation of `split` runs on: every test task, or as many train tasks
    as there are test tasks, drawn without replacement (oyster's `_do_eval` protocol)."""
    if split == "test":
        return np.asarray(family.test_ids)
    if split == "train":
        n = min(len(family.test_ids), len(family.train_ids))
        return rng.choice(family.train_ids, size=n, replace=False)
    raise ValueError(f"unknown task split {split!r}; valid splits: train, test.")
