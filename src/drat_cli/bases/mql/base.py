"""The `mql` base: Meta-Q-Learning (Fakoor et al., ICLR 2020), TD3 with a GRU history
context, meta-trained on the pooled data of all train tasks, adapted at evaluation by
propensity-weighted updates on that data (docs/design.md, "The MQL base").

One iteration: one episode on each of `num_tasks_sample` train tasks with the actor and
Gaussian exploration noise, all stepped together, into the store; then `num_train_steps`
TD3 steps on batches drawn uniformly from the pooled store, their history windows read out
of the stored trajectories. MQL transfers only at adaptation, by its own weights, so no
relabeler but `none` runs on it.

`run.device`: the actor, the twin critic, their targets and GRUs, their Adam states, the
drawn batches with their history windows and the adaptation's copies live on the device;
the simulator, the store and the propensity classifier stay on the host.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from drat_cli.api import Backend, Base, Relabeler, TaskFamily, TransferMode, ValueTarget
from drat_cli.bases.common import (
    evaluation_generator,
    evaluation_result,
    evaluation_tasks,
    load_streams_state,
    random_streams,
    refuse_relabeler,
    streams_state,
)
from drat_cli.bases.mql import history as hist
from drat_cli.bases.mql.adapt import AdaptSettings, adapt
from drat_cli.bases.mql.networks import Actor, Nets
from drat_cli.bases.mql.propensity import require_sklearn
from drat_cli.bases.mql.sampler import Rollout, rollout
from drat_cli.bases.mql.td3 import TD3
from drat_cli.buffers import TaskBuffers
from drat_cli.device import resolve_device, to_device
from drat_cli.ranges import check_config

VALID_RELABELERS = ("none",)


@dataclass
class MqlConfig:
    """Keys under `base:` for `mql`: the reference code's Walker (walker-rand-params) script
    unless noted; per-family refinements live in registry/envs/<env>.yaml under `bases: mql:`."""

    name: str = "mql"
    hidden_sizes: list[int] = field(default_factory=lambda: [300, 300])  # actor, each Q
    context_hidden: int = 30  # GRU state size (hiddens_conext)
    history_length: int = 10  # H previous (action, reward, observation) steps
    batch_size: int = 256
    lr: float = 8e-4  # Adam, actor and critic, meta-training
    discount: float = 0.99
    tau: float = 0.005  # target networks' soft update
    policy_noise: float = 0.2  # σ of the target policy's noise
    noise_clip: float = 0.5
    policy_freq: int = 3  # a policy (and target) step every policy_freq critic steps
    expl_noise: float = 0.2  # σ of the Gaussian exploration noise when collecting
    num_initial_steps: int = 2000  # per train task, uniform random actions, before training
    initial_path_fraction: float = 0.25  # those episodes end after this fraction of T
    num_tasks_sample: int = 5  # train tasks, one episode each, per iteration
    num_train_steps: int = 200  # TD3 steps per iteration
    replay_buffer_size: int = 1_000_000  # per task (the reference: 1e6 pooled)
    num_evals: int = 2  # deterministic episodes per task whose mean return is reported
    # adaptation (adapt.py)
    snapshot_size: int = 4000  # the newest transitions per train task the classifier reads
    snap_iters: int = 10  # unweighted steps on the new task's episode
    main_snap_iters: int = 400  # β-weighted steps on meta-training data
    sample_mult: int = 5  # their batches hold sample_mult · batch_size samples
    lam_csc: float = 0.06  # the classifier's C (inverse regularisation)
    classifier_max_iter: int = 2000
    beta_clip: float = 1.1  # f = wᵀx + b clamped below at −beta_clip: β ≤ e^beta_clip
    beta_obs_context: bool = True  # the classifier sees [observation, context]
    beta_prior_correction: bool = False  # ours: β estimates p_new/p_meta without n_new/n_meta
    normalized_beta: bool = False  # the reference class's default; its main.py turns it off
    beta_features: str = "meta"  # β from the meta-trained actor's features (ours; see docs)
    prox_coef: float = 0.1  # fixed: the reference scripts never turn ESS clipping on
    adapt_lr: float = 1e-3  # the reference's adaptation optimisers: Adam's default rate
    adapt_train_split: bool = False  # the reference evaluates train tasks unadapted

    RANGES: ClassVar[dict[str, str]] = {
        **dict.fromkeys(
            (
                "hidden_sizes",
                "context_hidden",
                "history_length",
                "batch_size",
                "policy_freq",
                "num_tasks_sample",
                "num_evals",
                "snapshot_size",
                "sample_mult",
                "classifier_max_iter",
            ),
            ">= 1",
        ),
        **dict.fromkeys(
            (
                "policy_noise",
                "noise_clip",
                "expl_noise",
                "num_initial_steps",
                "num_train_steps",
                "snap_iters",
                "main_snap_iters",
                "beta_clip",
                "prox_coef",
            ),
            ">= 0",
        ),
        **dict.fromkeys(("lr", "adapt_lr", "lam_csc"), "> 0"),
        "discount": "[0, 1]",
        "tau": "(0, 1]",
        "initial_path_fraction": "(0, 1]",
        "replay_buffer_size": ">= horizon",
        "beta_features": "{meta, adapted}",
    }


DISPLAY = ("loss/critic", "loss/actor", "mql/return_explore")


def check_relabeler(relabeler: Relabeler) -> None:
    """MQL meta-trains on each task's own data; its only transfer is the adaptation's."""
    refuse_relabeler(
        relabeler,
        "mql",
        (TransferMode.NONE,),
        q_critic=False,
        why="MQL meta-trains plain multi-task TD3 on every train task's own data and reuses "
        "other tasks' data only when it adapts, under its own propensity weights, so there "
        "is nothing for a relabeler to do",
        valid=VALID_RELABELERS,
        advice="; use --method mql or --relabel none.",
    )


class Mql:
    """MQL base plugin. `cfg` is the whole resolved run config (an omegaconf DictConfig)."""

    Config: ClassVar[type] = MqlConfig
    name = "mql"
    # no meta-batch (no `base.meta_batch`): its batches pool every train task's data
    draws_tasks_with_replacement: ClassVar[bool] = True
    # no sample transfer (relabeler `none` only): its `transfer:` section is never read
    transfer_defaults: ClassVar[Mapping[str, Any] | None] = None

    def __init__(
        self,
        cfg: Any,
        family: TaskFamily,
        backend: Backend,
        relabeler: Relabeler,
        target: ValueTarget,
    ) -> None:
        c = cfg.base
        check_relabeler(relabeler)
        check_config(c, self.Config, "base", horizon=int(family.max_path_length))
        require_sklearn()  # refused before anything is written, not at the first evaluation
        self.cfg, self.c, self.family = cfg, c, family
        self.num_evals = int(c.num_evals)
        self.horizon = int(family.max_path_length)
        self.H = int(c.history_length)
        self.device = resolve_device(str(cfg.run.device))
        self.rng, self.gen = random_streams(int(cfg.run.seed))
        hidden = [int(h) for h in c.hidden_sizes]
        nets = Nets.build(family.obs_dim, family.action_dim, hidden, int(c.context_hidden))
        self.nets = nets.to(self.device)  # initialised on the CPU from the seed, then moved
        self.td3 = TD3(
            self.nets,
            float(c.lr),
            float(c.discount),
            float(c.tau),
            float(c.policy_noise),
            float(c.noise_clip),
            int(c.policy_freq),
        )
        self.fields = hist.store_fields(family.obs_dim, family.action_dim)
        self.replay = TaskBuffers(
            len(family.tasks), self.fields, int(c.replay_buffer_size), tasks=family.train_ids
        )
        n_train, n_test = len(family.train_ids), len(family.test_ids)
        self.n_slots = max(int(c.num_tasks_sample), n_train, n_test * self.num_evals, 1)
        self.env = backend.make(family, self.n_slots)
        self.total_env_steps = 0
        self.settings = AdaptSettings(
            history_length=self.H,
            batch_size=int(c.batch_size),
            sample_mult=int(c.sample_mult),
            snap_iters=int(c.snap_iters),
            main_snap_iters=int(c.main_snap_iters),
            snapshot_size=int(c.snapshot_size),
            lam_csc=float(c.lam_csc),
            classifier_max_iter=int(c.classifier_max_iter),
            beta_clip=float(c.beta_clip),
            beta_obs_context=bool(c.beta_obs_context),
            beta_prior_correction=bool(c.beta_prior_correction),
            normalized_beta=bool(c.normalized_beta),
            beta_features=str(c.beta_features),
            prox_coef=float(c.prox_coef),
            adapt_lr=float(c.adapt_lr),
            discount=float(c.discount),
            tau=float(c.tau),
            policy_noise=float(c.policy_noise),
            noise_clip=float(c.noise_clip),
            policy_freq=int(c.policy_freq),
        )
        self.display: tuple[str, ...] = DISPLAY

    # -- data ---------------------------------------------------------------------------
    def run(
        self,
        actor: Actor | None,
        task_ids: np.ndarray,
        mode: str,
        rng: np.random.Generator,
        horizon: int | None = None,
    ) -> list[Rollout]:
        """One episode per entry of `task_ids`, in chunks of the env's slots."""
        out = []
        for start in range(0, len(task_ids), self.n_slots):
            out.append(
                rollout(
                    self.env,
                    actor,
                    np.asarray(task_ids[start : start + self.n_slots]),
                    horizon or self.horizon,
                    self.H,
                    self.family.action_dim,
                    mode,
                    rng,
                    float(self.c.expl_noise),
                )
            )
        return out

    def store(self, rolls: list[Rollout]) -> int:
        steps = 0
        for roll in rolls:
            for k in range(len(roll.task_ids)):
                self.replay.add_path(int(roll.task_ids[k]), roll.path(k))
            steps += roll.steps
        return steps

    def initial_collection(self) -> dict[str, float]:
        """Uniform random actions on every train task until each has `num_initial_steps`,
        in episodes cut at `initial_path_fraction` of T (the reference's burn-in)."""
        c = self.c
        short = max(1, int(np.ceil(float(c.initial_path_fraction) * self.horizon)))
        need = int(c.num_initial_steps)
        train = self.family.train_ids
        steps = 0
        while True:
            todo = train[self.replay.size[train] < need]
            if len(todo) == 0:
                break
            steps += self.store(self.run(None, todo, "random", self.rng, short))
        self.total_env_steps += steps
        return {"collect/steps": float(steps)}

    def draw(self) -> hist.Batch:
        """A pooled batch, drawn on the host and moved to the networks' device."""
        batch = hist.draw_pooled(
            self.replay, self.family.train_ids, int(self.c.batch_size), self.gen, self.H
        )
        return to_device(batch, self.device)

    # -- one iteration ----------------------------------------------------------------
    def train_iteration(self, iteration: int) -> dict[str, float]:
        c = self.c
        train = self.family.train_ids
        k = min(int(c.num_tasks_sample), len(train))
        tasks = self.rng.choice(train, size=k, replace=False)
        rolls = self.run(self.nets.actor, tasks, "explore", self.rng)
        steps = self.store(rolls)
        self.total_env_steps += steps
        losses = self.td3.train(int(c.num_train_steps), self.draw, self.gen)
        return {
            "collect/steps": float(steps),
            "mql/return_explore": float(np.concatenate([r.returns() for r in rolls]).mean()),
            "loss/critic": losses["critic"],
            "loss/actor": losses["actor"],
        }

    # -- evaluation -------------------------------------------------------------------
    def mean_returns(self, actor: Actor, task_ids: np.ndarray, n_ep: int, rng) -> np.ndarray:
        """Mean return of `n_ep` deterministic episodes per task `[len(task_ids)]`."""
        rolls = self.run(actor, np.repeat(task_ids, n_ep), "deterministic", rng)
        returns = np.concatenate([r.returns() for r in rolls])
        return returns.reshape(len(task_ids), n_ep).mean(-1)

    def evaluate(
        self, split: str, episodes: int | None, rng: np.random.Generator
    ) -> dict[str, Any]:
        """Test tasks: adapted on a copy of the networks, one task at a time (adapt.py); the
        return of the snapshot episode is the unadapted one (`returns.pre`). Train tasks (as
        many as test tasks) are evaluated unadapted, as the reference code does, unless
        `adapt_train_split`. Nothing of the meta-trained state changes."""
        fam = self.family
        task_ids = evaluation_tasks(fam, split, rng)
        n_ep = self.num_evals if episodes is None else int(episodes)
        gen = evaluation_generator(rng)
        if split == "train" and not bool(self.c.adapt_train_split):
            per_task = self.mean_returns(self.nets.actor, task_ids, n_ep, rng)
            return evaluation_result(split, task_ids, per_task)
        per_task, pre, infos = self.adapted_returns(task_ids, n_ep, rng, gen)
        return evaluation_result(
            split,
            task_ids,
            per_task,
            pre_per_task=[float(x) for x in pre],
            returns={"pre": float(pre.mean())},
            adaptation={k: float(np.mean([i[k] for i in infos])) for k in infos[0]},
        )

    def adapted_returns(
        self, task_ids: np.ndarray, n_ep: int, rng: np.random.Generator, gen: torch.Generator
    ) -> tuple[np.ndarray, np.ndarray, list[dict[str, float]]]:
        snaps = self.run(self.nets.actor, task_ids, "deterministic", rng)
        pre = np.concatenate([r.returns() for r in snaps])
        paths = [r.path(k) for r in snaps for k in range(len(r.task_ids))]
        per_task, infos = np.zeros(len(task_ids)), []
        capacity = max(int(self.c.snapshot_size), self.horizon)
        for i, (task, path) in enumerate(zip(task_ids, paths, strict=True)):
            snapshot = TaskBuffers(1, self.fields, capacity)
            snapshot.add_path(0, path)
            nets, info = adapt(
                self.nets, snapshot, self.replay, self.family.train_ids, self.settings, gen
            )
            per_task[i] = self.mean_returns(nets.actor, np.array([task]), n_ep, rng)[0]
            infos.append(info)
        return per_task, pre, infos

    # -- state ------------------------------------------------------------------------
    def env_steps(self) -> int:
        return self.total_env_steps

    def state_dict(self, buffers: bool = True) -> dict[str, Any]:
        """`buffers=False` keeps what evaluation needs: the networks and the store, since
        adaptation reads the meta-training data."""
        state: dict[str, Any] = {
            "nets": self.nets.state_dict(),
            "replay": self.replay.state_dict(),
            "total_env_steps": self.total_env_steps,
        }
        if buffers:
            state.update(
                {
                    "optim": self.td3.state_dict(),
                    **streams_state(self.rng, self.gen),
                }
            )
        return state

    def load_state_dict(self, state: dict[str, Any], weights_only: bool = False) -> None:
        self.nets.load_state_dict(state["nets"])
        self.replay.load_state_dict(state["replay"])
        self.total_env_steps = int(state["total_env_steps"])
        if weights_only:
            return
        self.td3.load_state_dict(state["optim"])
        load_streams_state(state, self.rng, self.gen)


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Base] = Mql
