"""What `drat estimate` (estimate.py) and a training run's truth check (truth_check.py)
share: a PEARL agent as the policy the truth rolls out, one latent per task
(`CheckpointPolicy`), and the family state of an observation (`state_from_obs`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from drat_cli.config import ConfigError


class CheckpointPolicy:
    """A PEARL run's policy π(a | s, z_k), one latent per task (z_k ~ q(z | task k's
    context from the run's encoder buffers), drawn once): the tanh-squashed Gaussian, its
    log-probability of the pre-squash action as PEARL stores it."""

    uses_obs = True
    deterministic = False

    def __init__(self, agent: Any, z: Any, seed: int) -> None:
        import torch

        self.agent, self.z = agent, z  # z: [n_tasks, latent], indexed by task id
        self.gen = torch.Generator().manual_seed(int(seed))

    def draw(
        self, task_ids: np.ndarray, obs: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        import torch

        with torch.no_grad():
            dev = self.agent.vf.last.weight.device
            o = torch.as_tensor(obs, dtype=torch.float32).to(dev)
            z = self.z[torch.as_tensor(task_ids)].to(dev)
            a, pre, lp = (x.cpu() for x in self.agent.act(o, z, False, self.gen))
        return a.double().numpy(), pre.double().numpy(), lp.double().numpy().reshape(-1)

    def sample(self, task_ids: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> Any:
        return self.draw(task_ids, obs, rng)[0]


def state_from_obs(family: Any, obs: np.ndarray, like_state: np.ndarray) -> np.ndarray:
    """The family state of observations `obs[..., obs_dim]` (a model's prediction), taking
    what the observation leaves out from `like_state` (hopper and walker: the x position,
    which neither dynamics nor rewards depend on; the current state's x is used)."""
    obs = np.asarray(obs, dtype=np.float64)
    if int(family.obs_dim) == int(family.state_dim):
        return obs.copy()
    if int(family.obs_dim) == int(family.state_dim) - 1:
        return np.concatenate([np.asarray(like_state)[..., :1], obs], axis=-1)
    raise ConfigError(f"env {family.name!r}: its observations do not determine its state.")


def rollout_starts(
    family: Any, task_ids: np.ndarray, obs: np.ndarray, k: int, rng: np.random.Generator
) -> tuple[Any, np.ndarray]:
    """A simulator of `k` slots per start, under the starts' tasks, and the full simulator
    states of the observations `obs[n]` (the rest of each state from a reset), for
    `truth.mc_values(sim, policy, task_ids, full, k, ...)`."""
    from drat_cli.truth import SettableSim

    n = len(task_ids)
    sim = SettableSim(family, n * int(k))
    sim.set_tasks(np.repeat(task_ids, int(k)))
    sim.reset(rng)
    template = sim.get_state()[:n]
    state = state_from_obs(family, obs, np.zeros((n, int(family.state_dim))))
    return sim, sim.with_family_state(template, state)
