"""The protocol of a meta-RL base (`Base`): what the training loop calls on it.

Re-exported by `drat_cli.api`; plugins import it from `drat_cli.plugin`. What a base is
lent and given back by the sample transfer is in `drat_cli.api_transfer`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Base(Protocol):
    """A meta-RL learner: owns its networks, buffers and RNG-driven collection.

    Built as `Base(cfg, family, backend, relabeler, target)` with the whole run config;
    it makes its environments with `backend.make(family, n)` and runs the sample transfer
    through `drat_cli.plugin.SampleTransfer(relabeler, target, family, settings, generator,
    device)`, `settings` from the run config's `transfer:` section
    (`TransferSettings.from_config(cfg.transfer)`), giving it its `TaskBuffers` store and
    its `WindowCritic` (docs/plugins.md, "A base", walks through the example plugin's `sac`
    base).
    """

    Config: ClassVar[type[Any]]  # a dataclass of its `base:` keys, with `name`
    name: str  # the base's registered name
    num_evals: int  # evaluation repeats per task when `evaluate` is given no count
    display: tuple[str, ...]  # progress keys the live display shows beside returns
    # optional: whether a gradient step draws its `base.meta_batch` tasks with replacement;
    # drat's notice when the meta-batch exceeds the train tasks says what that means
    draws_tasks_with_replacement: ClassVar[bool] = True
    # optional: the `transfer:` keys whose defaults differ on this base, over the sample
    # transfer's own (TransferSettings); None: the base runs no sample transfer
    transfer_defaults: ClassVar[Mapping[str, Any] | None] = {}

    def initial_collection(self) -> dict[str, float]:
        """Collect the data training starts from (called once, before iteration 0)."""
        ...

    def train_iteration(self, iteration: int) -> dict[str, float]:
        """One iteration: collect, transfer, update; its metrics (`loss/*` are guarded
        against NaN and inf)."""
        ...

    def evaluate(
        self, split: str, episodes: int | None, rng: np.random.Generator
    ) -> dict[str, Any]:
        """Returns on the "test" or "train" tasks: `mean`, `std`, `task_ids`, `per_task`
        and optionally `returns` (stage -> mean), drawing only from `rng`."""
        ...

    def env_steps(self) -> int:
        """Environment steps collected so far."""
        ...

    def state_dict(self, buffers: bool = True) -> dict[str, Any]:
        """Everything a resume needs (`buffers=False`: what evaluation needs), tensors and
        plain Python values only; the transfer component's state under it."""
        ...

    def load_state_dict(self, state: dict[str, Any], weights_only: bool = False) -> None:
        """Restore `state_dict(buffers=not weights_only)`."""
        ...
