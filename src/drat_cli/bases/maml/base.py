"""The `maml` base: a MAML-style gradient meta-learner (ProMP's LVC inner step, PPO or TRPO
outer step) with DRaT's sample transfer in its inner step (docs/design.md, "MAML").

One iteration: draw `meta_batch` train tasks; collect `rollouts_per_task` episodes of each
with the pre-update policy π_θ, all in one batched env; fit every task's baseline and its
normalised GAE(λ) advantages; with a transferring relabeler, hand the pre-update episodes
to the transfer component (the store holds them alone), which selects D_j among them,
weighs them and returns targets y_t, whose advantages y_t − V̂_j(s_t) join task j's inner
loss with weight `transfer_coef`; adapt (θ'_k = θ + α ∇J_in,k) and collect post-update
episodes with every task's θ'_k; one outer step re-adapting from the stored pre-update
batch. `inner_steps` > 1 collects again after every inner step (ProMP).

`run.device`: θ, its Adam state, the samples, the baselines' values and advantages, the
adaptation and the meta-gradient live on the device, with the transfer component's p_ψ and
targets; the simulator, the store and the ridge solves of the baselines (a few small
F × F systems in numpy, whose numbers CPU runs keep) stay on the host.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np
import torch

from drat_cli.api import (
    Backend,
    Base,
    Relabeler,
    TaskFamily,
    TransferMode,
    TransferRows,
    ValueTarget,
)
from drat_cli.bases.common import (
    evaluation_generator,
    evaluation_result,
    evaluation_tasks,
    load_streams_state,
    random_streams,
    refuse_relabeler,
    streams_state,
)
from drat_cli.bases.maml import baseline as bl
from drat_cli.bases.maml.critic_view import MamlCritic
from drat_cli.bases.maml.losses import Samples, adapt
from drat_cli.bases.maml.outer import PPOOuter, TRPOOuter
from drat_cli.bases.maml.policy import PolicySpec
from drat_cli.bases.maml.sampler import Rollouts, collect
from drat_cli.buffers import TaskBuffers, transition_fields
from drat_cli.device import resolve_device
from drat_cli.ranges import check_config
from drat_cli.transfer import SampleTransfer, TransferSettings

VALID_RELABELERS = ("none", "return", "air")  # the built-ins check_relabeler lets through


@dataclass
class MamlConfig:
    """Keys under `base:` for `maml` (ProMP's MuJoCo settings unless noted); per-family
    refinements live in registry/envs/<env>.yaml under `bases: maml:`."""

    name: str = "maml"
    hidden_sizes: list[int] = field(default_factory=lambda: [64, 64])  # tanh layers
    init_std: float = 1.0  # σ of the Gaussian policy at the start (state-independent)
    meta_batch: int = 20  # tasks per iteration
    rollouts_per_task: int = 20  # episodes per task per stage (pre / post update)
    inner_lr: float = 0.1  # α
    inner_steps: int = 1
    first_order: bool = False  # ablation: d θ'/d θ = I (drops the Hessian term)
    outer: str = "ppo"  # ppo (ProMP) | trpo (the MAML paper's)
    outer_lr: float = 1e-3  # Adam, ppo
    ppo_epochs: int = 5
    clip_eps: float = 0.3
    target_inner_kl: float = 0.01
    init_inner_kl_penalty: float = 5e-4
    adaptive_inner_kl: bool = True
    max_kl: float = 0.01  # trpo
    cg_iters: int = 10
    cg_damping: float = 1e-5
    backtrack_ratio: float = 0.8
    max_backtracks: int = 15
    discount: float = 0.99
    gae_lambda: float = 1.0
    baseline_reg: float = 1e-5
    normalize_adv: bool = True
    num_evals: int = 10  # episodes per task at evaluation, for adapting and for the returns
    # how transferred rows join the inner step (the sample transfer's own settings are the
    # `transfer:` section): their weight relative to an own row, and the Q̂ the DR
    # recursion uses (critic_view.py)
    transfer_coef: float = 1.0
    q_hat: str = "td"

    RANGES: ClassVar[dict[str, str]] = {
        **dict.fromkeys(
            (
                "hidden_sizes",
                "meta_batch",
                "rollouts_per_task",
                "inner_steps",
                "ppo_epochs",
                "cg_iters",
                "max_backtracks",
                "num_evals",
            ),
            ">= 1",
        ),
        **dict.fromkeys(
            (
                "init_std",
                "inner_lr",
                "outer_lr",
                "target_inner_kl",
                "max_kl",
                "clip_eps",
            ),
            "> 0",
        ),
        **dict.fromkeys(
            (
                "init_inner_kl_penalty",
                "cg_damping",
                "baseline_reg",
                "transfer_coef",
            ),
            ">= 0",
        ),
        "backtrack_ratio": "(0, 1)",
        "discount": "[0, 1]",
        "gae_lambda": "[0, 1]",
        "outer": "{ppo, trpo}",
        "q_hat": "{td, value}",
    }


DISPLAY = ("maml/return_pre", "maml/return_post", "loss/outer")


def check_relabeler(relabeler: Relabeler) -> None:
    """MAML transfers only by TRANSFER relabelers that need no Q critic (nor hindsight
    slots, a HINDSIGHT relabeler's)."""
    refuse_relabeler(
        relabeler,
        "maml",
        (TransferMode.NONE, TransferMode.TRANSFER),
        q_critic=False,
        why="MAML's inner step takes transferred trajectories from the meta-batch's own "
        "pre-update episodes, weighted by its linear baselines, and it has neither the Q "
        "critic and context encoder that HFR scores trajectories with nor the hindsight "
        "meta-batch slots HTR rewrites",
        valid=VALID_RELABELERS,
        advice=" (with any value target: td, is, dr, drae, drae-mb); use --method maml or "
        "--method maml-drat.",
    )


class Maml:
    """MAML base plugin. `cfg` is the whole resolved run config (an omegaconf DictConfig)."""

    Config: ClassVar[type] = MamlConfig
    name = "maml"
    # an iteration's meta-batch is drawn without replacement (at most every train task once)
    draws_tasks_with_replacement: ClassVar[bool] = False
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
        c = cfg.base
        check_relabeler(relabeler)
        check_config(c, self.Config, "base", horizon=int(family.max_path_length))
        self.cfg, self.c, self.family = cfg, c, family
        self.num_evals = int(c.num_evals)
        self.horizon = int(family.max_path_length)
        self.device = resolve_device(str(cfg.run.device))
        self.rng, self.gen = random_streams(int(cfg.run.seed))
        self.spec = PolicySpec(
            family.obs_dim, family.action_dim, tuple(int(h) for h in c.hidden_sizes)
        )
        # initialised on the CPU from the seed, then moved
        theta = self.spec.init(self.gen, float(c.init_std)).to(self.device)
        self.theta = torch.nn.Parameter(theta)
        inner_lr, first_order = float(c.inner_lr), bool(c.first_order)
        self.outer: PPOOuter | TRPOOuter
        if str(c.outer) == "ppo":
            self.outer = PPOOuter(
                self.spec,
                self.theta,
                lr=float(c.outer_lr),
                epochs=int(c.ppo_epochs),
                clip_eps=float(c.clip_eps),
                inner_steps=int(c.inner_steps),
                target_inner_kl=float(c.target_inner_kl),
                init_kl_penalty=float(c.init_inner_kl_penalty),
                adaptive_kl=bool(c.adaptive_inner_kl),
                inner_lr=inner_lr,
                first_order=first_order,
            )
        else:
            self.outer = TRPOOuter(
                self.spec,
                self.theta,
                max_kl=float(c.max_kl),
                cg_iters=int(c.cg_iters),
                cg_damping=float(c.cg_damping),
                backtrack_ratio=float(c.backtrack_ratio),
                max_backtracks=int(c.max_backtracks),
                inner_lr=inner_lr,
                first_order=first_order,
            )
        n_train = len(family.train_ids)
        self.meta_batch = min(int(c.meta_batch), n_train)
        self.env = backend.make(family, self.meta_batch * int(c.rollouts_per_task))
        self.eval_backend = backend
        self.eval_env: Any = None  # built at the first evaluation
        self.total_env_steps = 0
        self.critic = MamlCritic(
            len(family.tasks),
            bl.n_features(family.obs_dim),
            self.horizon,
            float(c.discount),
            str(c.q_hat),
            device=self.device,
        )
        self.transfer = SampleTransfer(
            relabeler,
            target,
            family,
            TransferSettings.from_config(cfg.transfer),
            generator=self.gen,
            device=self.device,
        )
        self.transferring = self.transfer.mode is TransferMode.TRANSFER
        # the store holds one iteration's pre-update episodes (on-policy: cleared each time)
        self.store = TaskBuffers(
            len(family.tasks),
            transition_fields(family.obs_dim, family.state_dim, family.action_dim),
            max(int(c.rollouts_per_task) * self.horizon, 1),
            tasks=family.train_ids,
        )
        self.display: tuple[str, ...] = DISPLAY

    # -- samples ------------------------------------------------------------------------
    def process(self, roll: Rollouts) -> tuple[Samples, np.ndarray]:
        """The loss rows of rollouts with their advantages normalised per task (when
        `normalize_adv`), and the baselines' coefficients."""
        samples, coef, adv, valid = self.unnormalised(roll)
        return self.normalised(samples, adv, valid), coef

    def unnormalised(
        self, roll: Rollouts
    ) -> tuple[Samples, np.ndarray, torch.Tensor, torch.Tensor]:
        """The loss rows of rollouts: baselines fitted per task and GAE(λ) advantages, not
        yet normalised; returns the samples, the coefficients, the advantages in float64
        `[K, N]` and their validity mask. Everything but the ridge solve runs on the device."""
        c, dev = self.c, self.device
        k, r, T = roll.valid.shape
        valid = torch.from_numpy(roll.valid).to(dev)
        reward = torch.from_numpy(roll.data["reward"]).to(dev).double()
        obs = torch.from_numpy(roll.data["obs"]).to(dev)
        step = torch.arange(T, device=dev).expand(k, r, T)
        feats = bl.features(obs.double(), step, T)
        returns = bl.discounted_returns(reward, valid, float(c.discount))
        coef = bl.fit(
            feats.reshape(k, r * T, -1).cpu().numpy(),
            returns.reshape(k, r * T).cpu().numpy(),
            roll.valid.reshape(k, r * T),
            float(c.baseline_reg),
        )
        values = (feats * torch.from_numpy(coef).to(dev)[:, None, None, :]).sum(-1)
        adv = bl.gae(reward, values, valid, float(c.discount), float(c.gae_lambda))
        flat_valid = valid.reshape(k, r * T)
        adv = adv.reshape(k, r * T)
        samples = Samples(
            obs=obs.reshape(k, r * T, -1),
            action=torch.from_numpy(roll.data["raw_action"]).to(dev).reshape(k, r * T, -1),
            logp=torch.from_numpy(roll.data["logp"]).to(dev).reshape(k, r * T),
            adv=adv.float(),
            weight=flat_valid.float(),
        )
        return samples, coef, adv, flat_valid

    def normalised(self, s: Samples, adv: torch.Tensor, valid: torch.Tensor) -> Samples:
        """`s` with the float64 advantages `adv` normalised per task over `valid` rows."""
        if bool(self.c.normalize_adv):
            adv, _, _ = bl.normalise(adv, valid)
        return replace(s, adv=adv.float())

    def with_transferred(
        self, s: Samples, adv: torch.Tensor, valid: torch.Tensor, rows: TransferRows | None
    ) -> Samples:
        """`s` with task k's transferred rows appended (advantages y − V̂_k(s), weight
        `transfer_coef`), then every advantage normalised per task over the task's own and
        transferred rows together: on a sparse family a task whose own episodes saw no
        reward has own advantages that are all 0, and its own std alone (0) would blow the
        transferred ones up. The layout is worked out on the host, the rows stay on the
        device."""
        if rows is None or len(rows) == 0:
            return self.normalised(s, adv, valid)
        assert rows.pre_tanh_action is not None and rows.behaviour_logp is not None
        assert rows.value is not None
        k, dev = len(s), self.device
        slot = rows.slot.cpu().numpy()
        order = np.argsort(slot, kind="stable")
        slot = slot[order]
        counts = np.bincount(slot, minlength=k)
        width = int(counts.max())
        pos = np.arange(len(slot)) - np.concatenate([[0], np.cumsum(counts)[:-1]])[slot]
        at = (torch.from_numpy(slot).to(dev), torch.from_numpy(pos).to(dev))
        o = torch.from_numpy(order).to(dev)

        def pad(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
            out = torch.zeros((k, width, *x.shape[1:]), dtype=dtype, device=dev)
            out[at] = x.to(dtype)
            return out

        moved = pad(rows.target[o].double() - rows.value[o].double(), torch.float64)
        present = pad(torch.ones(len(slot), dtype=torch.bool, device=dev), torch.bool)
        both = self.normalised(
            replace(
                s,
                obs=torch.cat([s.obs, pad(rows.obs[o], torch.float32)], 1),
                action=torch.cat([s.action, pad(rows.pre_tanh_action[o], torch.float32)], 1),
                logp=torch.cat([s.logp, pad(rows.behaviour_logp[o], torch.float32)], 1),
            ),
            torch.cat([adv, moved], 1),
            torch.cat([valid, present], 1),
        )
        coef = torch.full((len(slot),), float(self.c.transfer_coef), device=dev)
        if rows.weight is not None:  # `target.weighting: loss`: w_d / mean_slot(w_d), clipped
            coef = coef * rows.weight[o].to(coef)
        w = pad(coef, torch.float32)
        return replace(both, weight=torch.cat([s.weight, w], 1))

    def _transfer(self, roll: Rollouts, coef: np.ndarray) -> tuple[TransferRows | None, dict]:
        """The pre-update episodes into the store, then the transfer component's rows."""
        store = self.store
        for t in self.family.train_ids:
            store.clear(int(t))
        k, r = roll.length.shape
        for i in range(k):
            for j in range(r):
                store.add_path(int(roll.task_ids[i]), roll.path(i, j))
        self.critic.set_baselines(roll.task_ids, coef)
        out = self.transfer.prepare(
            store, self.critic, self.rng, self.gen, task_ids=np.sort(roll.task_ids)
        )
        rows = self.transfer.critic_rows(
            roll.task_ids, self.critic.infer_z(roll.task_ids), self.critic, self.rng
        )
        out.update(self.transfer.end_iteration(self.critic, self.rng))
        out["maml/transfer_rows"] = float(0 if rows is None else len(rows))
        return rows, out

    # -- one iteration ----------------------------------------------------------------
    def initial_collection(self) -> dict[str, float]:
        return {}  # on-policy: every iteration collects its own data

    def train_iteration(self, iteration: int) -> dict[str, float]:
        c = self.c
        tasks = self.rng.choice(self.family.train_ids, size=self.meta_batch, replace=False)
        out: dict[str, float] = {}
        steps = 0
        params = self.theta.detach().clone()
        sampled_with, pre = [params], []
        for stage in range(int(c.inner_steps)):
            roll = collect(
                self.env,
                self.spec,
                params,
                tasks,
                int(c.rollouts_per_task),
                self.horizon,
                self.rng,
                self.gen,
            )
            steps += roll.steps
            samples, coef, adv, valid = self.unnormalised(roll)
            if stage == 0:
                out["maml/return_pre"] = float(roll.returns().mean())
            if stage == 0 and self.transferring:
                rows, transfer_out = self._transfer(roll, coef)
                out.update(transfer_out)
                samples = self.with_transferred(samples, adv, valid, rows)
            else:
                samples = self.normalised(samples, adv, valid)
            pre.append(samples)
            # the adapted parameters only act here (first_order: the same values, no graph)
            params = adapt(self.spec, params, [samples], float(c.inner_lr), True)[-1].detach()
            sampled_with.append(params)
        roll = collect(
            self.env,
            self.spec,
            params,
            tasks,
            int(c.rollouts_per_task),
            self.horizon,
            self.rng,
            self.gen,
        )
        steps += roll.steps
        out["maml/return_post"] = float(roll.returns().mean())
        post, _ = self.process(roll)
        out.update(self.outer.step(pre, post, sampled_with))
        self.total_env_steps += steps
        out["collect/steps"] = float(steps)
        return out

    # -- evaluation -------------------------------------------------------------------
    def evaluate(
        self, split: str, episodes: int | None, rng: np.random.Generator
    ) -> dict[str, Any]:
        """Adapt on every task of `split` from the pre-update policy ("train": as many train
        tasks as test tasks): the mean return of the pre-update episodes and after each
        inner step, reported separately (the last one is the result)."""
        c, fam = self.c, self.family
        task_ids = evaluation_tasks(fam, split, rng)
        n_ep = self.num_evals if episodes is None else int(episodes)
        gen = evaluation_generator(rng)
        if self.eval_env is None or self.eval_env.n < len(task_ids) * n_ep:
            self.eval_env = self.eval_backend.make(fam, len(task_ids) * n_ep)
        n_stages = int(c.inner_steps) + 1
        stage_returns = np.zeros((n_stages, len(task_ids)))
        params = self.theta.detach().clone()
        for stage in range(n_stages):
            roll = collect(self.eval_env, self.spec, params, task_ids, n_ep, self.horizon, rng, gen)
            stage_returns[stage] = roll.returns().mean(-1)
            if stage < n_stages - 1:
                samples, _ = self.process(roll)
                params = adapt(self.spec, params, [samples], float(c.inner_lr), True)[-1].detach()
        returns = {"pre": float(stage_returns[0].mean())}
        returns.update({f"step{i}": float(stage_returns[i].mean()) for i in range(1, n_stages)})
        pre = [float(x) for x in stage_returns[0]]
        return evaluation_result(
            split, task_ids, stage_returns[-1], pre_per_task=pre, returns=returns
        )

    # -- state ------------------------------------------------------------------------
    def env_steps(self) -> int:
        return self.total_env_steps

    def state_dict(self, buffers: bool = True) -> dict[str, Any]:
        state: dict[str, Any] = {
            "policy": self.theta.detach().clone(),
            "total_env_steps": self.total_env_steps,
        }
        if buffers:
            state.update(
                {
                    "outer": self.outer.state_dict(),
                    "baselines": self.critic.coef.clone(),
                    **streams_state(self.rng, self.gen),
                    "transfer": self.transfer.state_dict(),
                    # the store is refilled every iteration and not saved; its episode ids
                    # go on from here on resume, as the relabeler's state expects (AIR)
                    "store_episodes": int(self.store.n_episodes),
                }
            )
        return state

    def load_state_dict(self, state: dict[str, Any], weights_only: bool = False) -> None:
        with torch.no_grad():
            self.theta.copy_(state["policy"])
        self.total_env_steps = int(state["total_env_steps"])
        if weights_only:
            return
        self.outer.load_state_dict(state["outer"])
        self.critic.coef = state["baselines"].to(self.device).clone()
        load_streams_state(state, self.rng, self.gen)
        self.transfer.load_state_dict(state["transfer"])
        self.store.n_episodes = int(state.get("store_episodes", 0))  # older checkpoints: 0


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[Base] = Maml
