"""The `pearl` base: PEARL (Rakelly et al. 2019) as oyster runs it, collection batched over tasks.

One iteration (`train_iteration`, DRaT's Algorithm 1 with PEARL as the base): sample
`num_tasks_sample` train tasks, clear their encoder buffers, collect prior / posterior /
extra-posterior data for all of them together; hand the iteration to the transfer
component (transfer/), which selects and weighs D_j; take `num_train_steps_per_itr`
gradient steps on `meta_batch` tasks, each with the transferred critic rows of its slots;
close the iteration (ρ_l, diagnostics). Evaluation follows oyster's `_do_eval` on every
test task at once (docs/design.md, "PEARL").
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from drat_cli.api import Backend, Base, Relabeler, TaskFamily, ValueTarget
from drat_cli.bases.common import (
    evaluation_generator,
    evaluation_result,
    evaluation_tasks,
    load_streams_state,
    random_streams,
    streams_state,
)
from drat_cli.bases.pearl.agent import PearlAgent
from drat_cli.bases.pearl.critic_view import PearlCritic
from drat_cli.bases.pearl.learner import PearlLearner
from drat_cli.bases.pearl.rollout import ONLINE, POSTERIOR, PRIOR, Phase, run_phases
from drat_cli.buffers import EpisodeSubset, TaskBuffers, transition_fields
from drat_cli.device import resolve_device, to_device
from drat_cli.ranges import check_config
from drat_cli.transfer import SampleTransfer, TransferSettings
from drat_cli.truth_check import true_value_check


@dataclass
class PearlConfig:
    """Keys under `base:` for `pearl`: oyster's `configs/default.py` values (44e20fd), the one
    place these defaults are written; per-family refinements live in registry/envs/<env>.yaml
    under `bases: pearl:`, presets in registry/presets/."""

    name: str = "pearl"
    latent_dim: int = 5  # z size
    net_size: int = 300  # width of Q1, Q2, V and the policy (net_depth layers)
    net_depth: int = 3
    encoder_hidden: list[int] = field(default_factory=lambda: [200, 200, 200])  # context MLP
    meta_batch: int = 16  # tasks per gradient step
    batch_size: int = 256  # RL transitions per task per gradient step
    embedding_batch_size: int = 64  # context transitions per task
    num_initial_steps: int = 2000  # per train task, z ~ prior, before training
    num_tasks_sample: int = 5  # train tasks collected on per iteration
    num_steps_prior: int = 400  # z ~ prior, to both buffers
    num_steps_posterior: int = 0  # z ~ posterior, to both buffers
    num_extra_rl_steps_posterior: int = 400  # z ~ posterior, RL buffer only
    num_train_steps_per_itr: int = 2000
    num_evals: int = 2  # evaluation repeats per task
    num_steps_per_eval: int = 600  # steps per evaluation rollout (whole trajectories)
    num_exp_traj_eval: int = 1  # trajectories before the posterior is first inferred
    discount: float = 0.99
    soft_target_tau: float = 0.005
    policy_lr: float = 3e-4
    qf_lr: float = 3e-4
    vf_lr: float = 3e-4
    context_lr: float = 3e-4
    reward_scale: float = 5.0
    kl_lambda: float = 0.1
    use_next_obs_in_context: bool = False
    policy_mean_reg_weight: float = 1e-3
    policy_std_reg_weight: float = 1e-3
    replay_buffer_size: int = 1_000_000  # per task
    # "family": the family's own reward (sparse in sparse families, what DRaT is about);
    # "dense": oyster's choice of training the critic on the dense reward.
    critic_reward: str = "family"
    # which SAC losses transferred rows join: "all" (Q with the target's targets, V and the
    # policy on their states, as Generalized Hindsight trains its relabelled copies) or
    # "critic" (the Q loss only, this project's behaviour before the fair baselines of
    # docs/results.md); the sample transfer's own settings are the `transfer:` section
    transfer_losses: str = "all"

    # valid values, checked by drat_cli.ranges.check_ranges before anything is built
    RANGES: ClassVar[dict[str, str]] = {
        **dict.fromkeys(
            (
                "latent_dim",
                "net_size",
                "net_depth",
                "encoder_hidden",
                "meta_batch",
                "batch_size",
                "embedding_batch_size",
                "num_initial_steps",
                "num_tasks_sample",
                "num_evals",
                "num_steps_per_eval",
            ),
            ">= 1",
        ),
        **dict.fromkeys(
            (
                "num_steps_prior",
                "num_steps_posterior",
                "num_extra_rl_steps_posterior",
                "num_train_steps_per_itr",
                "num_exp_traj_eval",
                "kl_lambda",
                "policy_mean_reg_weight",
                "policy_std_reg_weight",
            ),
            ">= 0",
        ),
        **dict.fromkeys(("policy_lr", "qf_lr", "vf_lr", "context_lr", "reward_scale"), "> 0"),
        "discount": "[0, 1]",
        "soft_target_tau": "(0, 1]",
        "replay_buffer_size": ">= horizon",
        "critic_reward": "{family, dense}",
        "transfer_losses": "{all, critic}",
    }


DISPLAY = ("loss/qf", "loss/vf", "loss/policy", "loss/kl")  # beside the returns, live


class Pearl:
    """PEARL base plugin. `cfg` is the whole resolved run config (an omegaconf DictConfig)."""

    Config: ClassVar[type] = PearlConfig
    name = "pearl"
    draws_tasks_with_replacement: ClassVar[bool] = True  # a step's tasks, as oyster draws them
    # the `transfer:` section at the sample transfer's own defaults (TransferSettings)
    transfer_defaults: ClassVar[Mapping[str, Any] | None] = {}

    def __init__(
        self,
        cfg: Any,
        family: TaskFamily,
        backend: Backend,
        relabeler: Relabeler,
        target: ValueTarget,
    ) -> None:
        self.cfg = cfg
        c = cfg.base
        check_config(c, self.Config, "base", horizon=int(family.max_path_length))
        self.c = c
        self.family = family
        self.num_evals = int(c.num_evals)
        self.rng, self.gen = random_streams(int(cfg.run.seed))
        self.device = resolve_device(str(cfg.run.device))
        self.agent = PearlAgent(
            obs_dim=family.obs_dim,
            action_dim=family.action_dim,
            latent_dim=int(c.latent_dim),
            net_size=int(c.net_size),
            net_depth=int(c.net_depth),
            encoder_hidden=tuple(int(h) for h in c.encoder_hidden),
            use_next_obs_in_context=bool(c.use_next_obs_in_context),
        ).to(self.device)  # initialised on the CPU from the seed, then moved
        self.learner = PearlLearner(
            self.agent,
            policy_lr=c.policy_lr,
            qf_lr=c.qf_lr,
            vf_lr=c.vf_lr,
            context_lr=c.context_lr,
            discount=c.discount,
            reward_scale=c.reward_scale,
            kl_lambda=c.kl_lambda,
            soft_target_tau=c.soft_target_tau,
            policy_mean_reg_weight=c.policy_mean_reg_weight,
            policy_std_reg_weight=c.policy_std_reg_weight,
            transfer_losses=str(c.transfer_losses),
        )
        n_tasks = len(family.tasks)
        fields = transition_fields(family.obs_dim, family.state_dim, family.action_dim)
        # storage for train tasks only: nothing is ever collected into a test task's buffer;
        # the encoder buffers (context) are episodes of the replay buffers, not a copy
        size, train = int(c.replay_buffer_size), family.train_ids
        self.replay = TaskBuffers(n_tasks, fields, size, tasks=train)
        self.encoder_buffer = EpisodeSubset(self.replay)
        n_eval = len(family.test_ids)
        self.n_slots = max(int(c.num_tasks_sample), n_eval, 1)
        self.env = backend.make(family, self.n_slots)
        self.total_env_steps = 0
        self.critic_key = "dense_reward" if c.critic_reward == "dense" else "reward"
        self.critic = PearlCritic(
            self.agent,
            self.replay,
            self.encoder_buffer,
            self.rng,
            self.gen,
            discount=float(c.discount),
            reward_scale=float(c.reward_scale),
            reward_field=self.critic_key,
            embedding_batch_size=int(c.embedding_batch_size),
        )
        self.transfer = SampleTransfer(
            relabeler,
            target,
            family,
            TransferSettings.from_config(cfg.transfer),
            generator=self.gen,
            device=self.device,
        )
        # meta-batch, batch and context sizes, read once (a config lookup per gradient step
        # costs as much as a small op)
        self._sizes = (int(c.meta_batch), int(c.batch_size), int(c.embedding_batch_size))
        self.display: tuple[str, ...] = DISPLAY

    # -- data ---------------------------------------------------------------------------
    def collect(self, task_ids: np.ndarray, phases: list[Phase]) -> int:
        """Collect for `task_ids` (in chunks of n_slots) into the buffers; returns env steps."""
        steps = 0

        def store(slot: int, path: dict[str, np.ndarray], phase: Phase, chunk: np.ndarray) -> None:
            nonlocal steps
            task = int(chunk[slot])
            steps += len(path["obs"])
            episode = self.replay.add_path(task, path)
            if phase.to_encoder:
                self.encoder_buffer.add(task, episode, len(path["obs"]))

        for start in range(0, len(task_ids), self.n_slots):
            chunk = np.asarray(task_ids[start : start + self.n_slots])
            run_phases(
                self.env,
                self.agent,
                chunk,
                phases,
                self.rng,
                self.gen,
                self.family.max_path_length,
                deterministic=False,
                on_path=functools.partial(store, chunk=chunk),
                sample_context=self.critic.context,
            )
        return steps

    def initial_collection(self) -> dict[str, float]:
        c = self.c
        steps = self.collect(self.family.train_ids, [Phase(int(c.num_initial_steps), PRIOR)])
        self.transfer.initial_collection_done(self.replay)  # HFR's moves leave it home
        self.total_env_steps += steps
        return {"collect/steps": float(steps)}

    def collection_phases(self) -> list[Phase]:
        c = self.c
        phases = []
        if c.num_steps_prior > 0:
            phases.append(Phase(int(c.num_steps_prior), PRIOR, to_encoder=True))
        if c.num_steps_posterior > 0:
            phases.append(Phase(int(c.num_steps_posterior), POSTERIOR, to_encoder=True))
        if c.num_extra_rl_steps_posterior > 0:
            phases.append(Phase(int(c.num_extra_rl_steps_posterior), POSTERIOR, to_encoder=False))
        return phases

    # -- one iteration ----------------------------------------------------------------
    def train_iteration(self, iteration: int) -> dict[str, float]:
        c = self.c
        # Alg. 1 lines 3–6: collect on a few train tasks, their context from fresh data only
        train_ids = self.family.train_ids
        k = min(int(c.num_tasks_sample), len(train_ids))
        tasks = self.rng.choice(train_ids, size=k, replace=False)
        for t in tasks:
            self.encoder_buffer.clear(int(t))
        steps = self.collect(tasks, self.collection_phases())
        self.total_env_steps += steps
        out: dict[str, float] = {"collect/steps": float(steps)}
        # Alg. 1 lines 7–10: sample transfer (p_ψ, D_j, w_d); nothing for plain PEARL
        out.update(self.transfer.prepare(self.replay, self.critic, self.rng, self.gen))
        # Alg. 1 lines 11–12: gradient steps
        sums: dict[str, torch.Tensor] = {}
        n_steps = int(c.num_train_steps_per_itr)
        for _ in range(n_steps):
            for key, value in self.gradient_step().items():
                sums[key] = sums.get(key, 0.0) + value
        out.update({key: float(v) / max(n_steps, 1) for key, v in sums.items()})
        # Alg. 1 line 13: ρ_l, and the transfer's diagnostics
        out.update(self.transfer.end_iteration(self.critic, self.rng))
        # every run.diagnose_every iterations: V̂ and the target against the simulator
        out.update(true_value_check(self, iteration))
        return out

    def draw_batch(self, indices: np.ndarray) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Context `[S, L, ctx]` and the RL batch of the slots' tasks, as the relabeler's batch
        transform leaves them (HTR's hindsight slots; unchanged otherwise)."""
        context = self.critic.context_fields(indices, self._sizes[2])
        batch = self.replay.sample(
            indices,
            self._sizes[1],
            self.gen,
            names=("obs", "action", self.critic_key, "next_obs", "terminal"),
        )
        self.transfer.transform_batch(context, batch, self.rng, self.gen)
        context, batch = to_device(context, self.device), to_device(batch, self.device)
        rows = self.agent.context_rows(
            context["obs"], context["action"], context["reward"], context["next_obs"]
        )
        return rows, batch

    def gradient_step(self) -> dict[str, torch.Tensor]:
        indices = self.rng.choice(self.family.train_ids, size=self._sizes[0])
        context, batch = self.draw_batch(indices)
        latents = self.learner.infer_latents(context, self.gen)
        # the transfer component's rows come back on its device, the networks' one
        transfer = self.transfer.critic_rows(indices, latents.z.detach(), self.critic, self.rng)
        return self.learner.update(
            batch["obs"],
            batch["action"],
            batch[self.critic_key],
            batch["next_obs"],
            batch["terminal"],
            latents,
            self.gen,
            transfer,
        )

    # -- evaluation -------------------------------------------------------------------
    def evaluate(
        self, split: str, episodes: int | None, rng: np.random.Generator
    ) -> dict[str, Any]:
        """oyster's `_do_eval` on every task of `split` ("train": as many as test tasks)."""
        c = self.c
        fam = self.family
        task_ids = evaluation_tasks(fam, split, rng)
        repeats = self.num_evals if episodes is None else int(episodes)
        gen = evaluation_generator(rng)
        phases = [Phase(int(c.num_steps_per_eval), ONLINE, to_encoder=False)]
        finals = np.zeros((repeats, len(task_ids)))
        curves: list[np.ndarray] = []
        for r in range(repeats):
            for start in range(0, len(task_ids), self.n_slots):
                chunk = task_ids[start : start + self.n_slots]
                trace = run_phases(
                    self.env,
                    self.agent,
                    chunk,
                    phases,
                    rng,
                    gen,
                    fam.max_path_length,
                    deterministic=True,
                    num_exp_traj=int(c.num_exp_traj_eval),
                    context_reward="reward",
                )
                for i, rets in enumerate(trace.returns):
                    finals[r, start + i] = rets[-1]
                    curves.append(np.asarray(rets))
        width = max(len(x) for x in curves)
        padded = np.full((len(curves), width), np.nan)
        for i, x in enumerate(curves):
            padded[i, : len(x)] = x
        online = [float(x) for x in np.nanmean(padded, axis=0)]
        return evaluation_result(split, task_ids, finals.mean(axis=0), online=online)

    # -- state ------------------------------------------------------------------------
    def env_steps(self) -> int:
        return self.total_env_steps

    def state_dict(self, buffers: bool = True) -> dict[str, Any]:
        """Everything a resume needs; `buffers=False` keeps only what evaluation needs."""
        state = {
            "agent": self.agent.state_dict(),
            "total_env_steps": self.total_env_steps,
        }
        if buffers:
            state.update(
                {
                    "optim": self.learner.state_dict(),
                    "replay": self.replay.state_dict(),
                    "encoder_buffer": self.encoder_buffer.state_dict(),
                    **streams_state(self.rng, self.gen),
                    "transfer": self.transfer.state_dict(),
                }
            )
        return state

    def load_state_dict(self, state: dict[str, Any], weights_only: bool = False) -> None:
        self.agent.load_state_dict(state["agent"])
        self.total_env_steps = int(state["total_env_steps"])
        if weights_only:
            return
        self.learner.load_state_dict(state["optim"])
        self.replay.load_state_dict(state["replay"])
        self.encoder_buffer.load_state_dict(state["encoder_buffer"])
        load_streams_state(state, self.rng, self.gen)
        self.transfer.load_state_dict(state["transfer"])


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Base] = Pearl
