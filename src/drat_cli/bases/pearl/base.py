"""The `pearl` base: PEARL (Rakelly et al. 2019) as oyster runs it, collection batched over tasks.

One iteration: sample `num_tasks_sample` train tasks, clear their encoder buffers, collect
prior / posterior / extra-posterior data for all of them together, then take
`num_train_steps_per_itr` gradient steps on `meta_batch` tasks. Evaluation follows oyster's
`_do_eval` on every test task at once (SPEC §2).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from drat_cli.bases.pearl.agent import PearlAgent
from drat_cli.bases.pearl.critic_view import PearlCriticView
from drat_cli.bases.pearl.learner import PearlLearner, TransferRows
from drat_cli.bases.pearl.rollout import ONLINE, POSTERIOR, PRIOR, Phase, run_phases
from drat_cli.bases.pearl.transfer import (
    TransferSet,
    evaluate_windows,
    hindsight_tensors,
    sample_windows,
)
from drat_cli.buffers import TaskBuffers, transition_fields


@dataclass
class PearlConfig:
    """oyster's `configs/default.py` values; per-family refinements live in registry/envs/."""

    name: str = "pearl"
    latent_dim: int = 5
    net_size: int = 300
    net_depth: int = 3
    encoder_hidden: list[int] = field(default_factory=lambda: [200, 200, 200])
    meta_batch: int = 16
    batch_size: int = 256
    embedding_batch_size: int = 64
    num_initial_steps: int = 2000
    num_tasks_sample: int = 5
    num_steps_prior: int = 400
    num_steps_posterior: int = 0
    num_extra_rl_steps_posterior: int = 400
    num_train_steps_per_itr: int = 2000
    num_evals: int = 2
    num_steps_per_eval: int = 600
    num_exp_traj_eval: int = 1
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
    replay_buffer_size: int = 1_000_000
    # "family": the family's own reward (sparse in sparse families, what DRaT is about);
    # "dense": oyster's choice of training the critic on the dense reward.
    critic_reward: str = "family"
    # transferred transitions mixed into each task's critic batch (SPEC §3)
    transfer_batch_size: int = 64
    # per-task dynamics ensemble p_ψ (used by the dr and drae value targets)
    dynamics_hidden: list[int] = field(default_factory=lambda: [128, 128])
    dynamics_train_steps: int = 100  # Adam steps per iteration on each task's own buffer
    dynamics_batch_size: int = 128
    dynamics_shared: bool = False  # one network conditioned on the task (paper Sec. 6)

    # valid values, checked by drat_cli.config.check_ranges before anything is built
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
                "dynamics_hidden",
                "dynamics_batch_size",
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
                "transfer_batch_size",
                "dynamics_train_steps",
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
    }


CRITIC_REWARDS = ("family", "dense")


class Pearl:
    """PEARL base plugin. `cfg` is the whole resolved run config (an omegaconf DictConfig)."""

    Config = PearlConfig
    name = "pearl"

    def __init__(self, cfg: Any, family: Any, backend: Any, relabeler: Any, target: Any) -> None:
        self.cfg = cfg
        c = cfg.base
        if c.critic_reward not in CRITIC_REWARDS:
            raise ValueError(
                f"base.critic_reward={c.critic_reward!r} is not valid; "
                f"valid values: {', '.join(CRITIC_REWARDS)}."
            )
        self.c = c
        self.family = family
        self.relabeler = relabeler
        self.target = target
        seed = int(cfg.run.seed)
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.agent = PearlAgent(
            obs_dim=family.obs_dim,
            action_dim=family.action_dim,
            latent_dim=int(c.latent_dim),
            net_size=int(c.net_size),
            net_depth=int(c.net_depth),
            encoder_hidden=tuple(int(h) for h in c.encoder_hidden),
            use_next_obs_in_context=bool(c.use_next_obs_in_context),
        )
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
        )
        n_tasks = len(family.tasks)
        fields = transition_fields(family.obs_dim, family.state_dim, family.action_dim)
        self.replay = TaskBuffers(n_tasks, fields, int(c.replay_buffer_size))
        self.encoder_buffer = TaskBuffers(n_tasks, fields, int(c.replay_buffer_size))
        n_eval = len(family.test_ids)
        self.n_slots = max(int(c.num_tasks_sample), n_eval, 1)
        self.env = backend.make(family, self.n_slots)
        self.total_env_steps = 0
        self.critic_key = "dense_reward" if c.critic_reward == "dense" else "reward"
        self.mode = getattr(relabeler, "mode", "none")
        self.needs_critic = bool(getattr(target, "needs_critic", target.name != "td"))
        horizon = int(getattr(target.cfg, "horizon", 1)) if self.needs_critic else 1
        self.horizon = max(1, min(horizon, family.max_path_length))
        self.dynamics = None
        if self.mode == "transfer" and getattr(target, "needs_dynamics", False):
            from drat_cli.dynamics import DynamicsEnsemble

            self.dynamics = DynamicsEnsemble(
                n_tasks=len(family.train_ids),
                obs_dim=family.obs_dim,
                action_dim=family.action_dim,
                hidden=tuple(int(h) for h in c.dynamics_hidden),
                shared=bool(c.dynamics_shared),
                generator=self.gen,
            )
        self.transfer_set: TransferSet | None = None
        self.hindsight: dict[str, torch.Tensor] | None = None
        self._diag_sums: dict[str, float] = {}
        self._diag_count = 0

    # -- data ---------------------------------------------------------------------------
    def collect(self, task_ids: np.ndarray, phases: list[Phase]) -> int:
        """Collect for `task_ids` (in chunks of n_slots) into the buffers; returns env steps."""
        steps = 0

        def store(slot: int, path: dict[str, np.ndarray], phase: Phase, chunk: np.ndarray):
            nonlocal steps
            task = int(chunk[slot])
            steps += len(path["obs"])
            self.replay.add_path(task, path)
            if phase.to_encoder:
                self.encoder_buffer.add_path(task, path)
            if self.mode != "none":
                self.relabeler.observe(task, path)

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
                on_path=lambda s, p, ph, chunk=chunk: store(s, p, ph, chunk),
                sample_context=self.sample_context,
            )
        return steps

    def sample_context(self, task_ids: np.ndarray) -> torch.Tensor:
        """Context [k, embedding_batch_size, ctx] from the encoder buffers (family reward)."""
        b = self.encoder_buffer.sample(
            task_ids,
            int(self.c.embedding_batch_size),
            self.gen,
            names=("obs", "action", "reward", "next_obs"),
        )
        return self.agent.context_rows(b["obs"], b["action"], b["reward"], b["next_obs"])

    def initial_collection(self) -> dict[str, float]:
        c = self.c
        steps = self.collect(self.family.train_ids, [Phase(int(c.num_initial_steps), PRIOR)])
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
        train_ids = self.family.train_ids
        k = min(int(c.num_tasks_sample), len(train_ids))
        tasks = self.rng.choice(train_ids, size=k, replace=False)
        for t in tasks:
            self.encoder_buffer.clear(int(t))
        steps = self.collect(tasks, self.collection_phases())
        self.total_env_steps += steps
        out: dict[str, float] = {"collect/steps": float(steps)}
        out.update(self.prepare_transfer())
        sums: dict[str, torch.Tensor] = {}
        n_steps = int(c.num_train_steps_per_itr)
        for _ in range(n_steps):
            metrics = self.gradient_step()
            for key, value in metrics.items():
                sums[key] = sums.get(key, 0.0) + value
        out.update({key: float(v) / max(n_steps, 1) for key, v in sums.items()})
        if self._diag_count:
            out.update({k: v / self._diag_count for k, v in self._diag_sums.items()})
        self._diag_sums, self._diag_count = {}, 0
        if self.transfer_set is not None:
            out.update(self.value_error_diagnostics())
        out.update({f"target/{k}": float(v) for k, v in self.target.end_iteration().items()})
        return out

    # -- sample transfer --------------------------------------------------------------
    def prepare_transfer(self) -> dict[str, float]:
        """Algorithm 1 lines 7–8 and the dynamics model: D_j for every train task, once."""
        self.transfer_set = None
        self.hindsight = None
        if self.mode == "none":
            return {}
        out: dict[str, float] = {}
        if self.dynamics is not None:
            out.update(self.fit_dynamics())
        critic = PearlCriticView(self)
        batch = self.relabeler.select(self.family, self.family.train_ids, self.rng, critic)
        if batch is None or len(batch) == 0:
            out["transfer/trajectories"] = 0.0
            return out
        out["transfer/trajectories"] = float(len(batch))
        if self.mode == "hindsight":
            self.hindsight = hindsight_tensors(batch)
            return out
        w_d = self.target.dynamics_weights(
            torch.as_tensor(batch.source_task),
            torch.as_tensor(batch.target_task),
            torch.as_tensor(batch.obs, dtype=torch.float32),
            torch.as_tensor(batch.action, dtype=torch.float32),
            torch.as_tensor(batch.next_obs, dtype=torch.float32),
            self.dynamics,
        )
        self.transfer_set = TransferSet.from_batch(batch, len(self.family.tasks), w_d)
        return out

    def fit_dynamics(self) -> dict[str, float]:
        """Train p_ψ^k on task k's own replay data for every train task (one batched model).

        The newest 10 % of each task's data is held out, and the held-out NLL per task
        (normalised space, nats per transition) is reported as its mean and worst task.
        """
        c = self.c
        views = [self.replay.task_view(int(k)) for k in self.family.train_ids]
        cut = [len(v["obs"]) - max(1, len(v["obs"]) // 10) for v in views]
        part = {
            split: {
                key: [
                    v[key][:n] if split == "fit" else v[key][n:]
                    for v, n in zip(views, cut, strict=True)
                ]
                for key in ("obs", "action", "next_obs")
            }
            for split in ("fit", "heldout")
        }
        fit, held = part["fit"], part["heldout"]
        out = self.dynamics.fit(
            fit["obs"],
            fit["action"],
            fit["next_obs"],
            steps=int(c.dynamics_train_steps),
            batch_size=int(c.dynamics_batch_size),
            generator=self.gen,
        )
        with torch.no_grad():
            nll = self.dynamics.heldout_nll(held["obs"], held["action"], held["next_obs"])
        nll = nll[torch.isfinite(nll)]
        if nll.numel():
            out["dynamics/heldout_nll_mean"] = float(nll.mean())
            out["dynamics/heldout_nll_worst"] = float(nll.max())
        return out

    def transfer_rows(self, indices: np.ndarray):
        """A callback for the learner: transferred critic rows for the meta-batch slots."""
        ts = self.transfer_set
        if ts is None or len(ts) == 0:
            return None
        per_slot = max(1, int(self.c.transfer_batch_size) // self.horizon)
        win, slots, rows = sample_windows(ts, indices, per_slot, self.horizon, self.rng)
        if len(slots) == 0:
            return None
        key = self.critic_key

        def rows_for(z: torch.Tensor) -> TransferRows:
            w = evaluate_windows(
                self.agent,
                win,
                z[slots],
                key,
                float(self.c.reward_scale),
                self.needs_critic,
                ts.source_task[rows],
                ts.target_task[rows],
            )
            target, diag = self.target.targets(w, float(self.c.discount))
            for k, v in diag.items():
                self._diag_sums[f"target/{k}"] = self._diag_sums.get(f"target/{k}", 0.0) + v
            self._diag_count += 1
            valid = w.valid
            n_rows = valid.shape
            return TransferRows(
                obs=win["obs"][valid],
                action=win["action"][valid],
                slot=slots[:, None].expand(n_rows)[valid],
                target=target[valid],
            )

        return rows_for

    def value_error_diagnostics(self, n: int = 64) -> dict[str, float]:
        """|mean V̂ − mean Monte-Carlo return| at trajectory starts of transferred data.

        The paper's Figs. 4–5: for V_DR (the target's recursion over whole trajectories)
        and for the plain critic V, both under the target task's latent and reward.
        """
        ts = self.transfer_set
        m = min(n, len(ts))
        rows = torch.from_numpy(self.rng.choice(len(ts), size=m, replace=False))
        T = ts.data["valid"].shape[1]
        win = {name: t[rows] for name, t in ts.data.items()}
        win["w_d"] = ts.w_d[rows]
        targets = ts.target_task[rows].numpy()
        with torch.no_grad():
            z = self.agent.sample_z(self.sample_context(targets), None, self.gen)
            w = evaluate_windows(
                self.agent,
                win,
                z,
                self.critic_key,
                float(self.c.reward_scale),
                True,
                ts.source_task[rows],
                ts.target_task[rows],
            )
        gamma = float(self.c.discount)
        disc = gamma ** torch.arange(T, dtype=torch.float32)
        mc = (w.reward * w.valid * disc).sum(-1)
        out = {"diag/value_error_v": float((w.v[:, 0].mean() - mc.mean()).abs())}
        values = getattr(self.target, "values", None)
        if values is not None:
            v_dr = values(w, gamma)[:, 0]
            out["diag/value_error_dr"] = float((v_dr.mean() - mc.mean()).abs())
        return out

    def gradient_step(self) -> dict[str, torch.Tensor]:
        c = self.c
        indices = self.rng.choice(self.family.train_ids, size=int(c.meta_batch))
        context = self.sample_context(indices)
        batch = self.replay.sample(
            indices,
            int(c.batch_size),
            self.gen,
            names=("obs", "action", self.critic_key, "next_obs", "terminal"),
        )
        if self.hindsight is not None:
            self.apply_hindsight_slots(context, batch)
        return self.learner.update(
            batch["obs"],
            batch["action"],
            batch[self.critic_key],
            batch["next_obs"],
            batch["terminal"],
            context,
            self.gen,
            transfer=self.transfer_rows(indices),
        )

    def apply_hindsight_slots(self, context: torch.Tensor, batch: dict[str, torch.Tensor]):
        """HTR: with probability relabel_prob a slot becomes one relabelled episode, used for
        both its context and its RL batch (in place)."""
        prob = float(self.relabeler.cfg.relabel_prob)
        n_slots = context.shape[0]
        chosen = np.flatnonzero(self.rng.random(n_slots) < prob)
        if len(chosen) == 0:
            return
        pool = self.hindsight
        ep = torch.from_numpy(self.rng.integers(0, pool["length"].shape[0], size=len(chosen)))
        lengths = pool["length"][ep].to(torch.float64)
        for size, target in ((context.shape[1], "context"), (batch["obs"].shape[1], "batch")):
            u = torch.rand((len(chosen), size), generator=self.gen, dtype=torch.float64)
            t = (u * lengths[:, None]).long()
            e = ep[:, None]
            obs, act = pool["obs"][e, t], pool["action"][e, t]
            rew, nxt = (
                pool[self.critic_key if target == "batch" else "reward"][e, t],
                pool["next_obs"][e, t],
            )
            slots = torch.from_numpy(chosen)
            if target == "context":
                context[slots] = self.agent.context_rows(obs, act, rew, nxt)
            else:
                batch["obs"][slots], batch["action"][slots] = obs, act
                batch[self.critic_key][slots], batch["next_obs"][slots] = rew, nxt
                batch["terminal"][slots] = pool["terminal"][e, t]

    # -- evaluation -------------------------------------------------------------------
    def evaluate(self, split: str, episodes: int | None, rng: np.random.Generator) -> dict:
        """oyster's `_do_eval` on every task of `split` ("train": as many as test tasks)."""
        c = self.c
        fam = self.family
        if split == "test":
            task_ids = fam.test_ids
        elif split == "train":
            task_ids = rng.choice(
                fam.train_ids, size=min(len(fam.test_ids), len(fam.train_ids)), replace=False
            )
        else:
            raise ValueError(f"unknown task split {split!r}; valid splits: train, test.")
        repeats = int(c.num_evals) if episodes is None else int(episodes)
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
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
        per_task = finals.mean(axis=0)
        width = max(len(x) for x in curves)
        padded = np.full((len(curves), width), np.nan)
        for i, x in enumerate(curves):
            padded[i, : len(x)] = x
        return {
            "split": split,
            "task_ids": [int(t) for t in task_ids],
            "per_task": [float(x) for x in per_task],
            "mean": float(per_task.mean()),
            "std": float(per_task.std()),
            "online": [float(x) for x in np.nanmean(padded, axis=0)],
        }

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
                    "rng": self.rng.bit_generator.state,
                    "gen": self.gen.get_state(),
                }
            )
            if self.dynamics is not None:
                state["dynamics"] = self.dynamics.state_dict()
                state["dynamics_optim"] = self.dynamics.optimizer.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any], weights_only: bool = False) -> None:
        self.agent.load_state_dict(state["agent"])
        self.total_env_steps = int(state["total_env_steps"])
        if weights_only:
            return
        self.learner.load_state_dict(state["optim"])
        self.replay.load_state_dict(state["replay"])
        self.encoder_buffer.load_state_dict(state["encoder_buffer"])
        self.rng.bit_generator.state = state["rng"]
        self.gen.set_state(state["gen"])
        if self.dynamics is not None:
            self.dynamics.load_state_dict(state["dynamics"])
            self.dynamics.optimizer.load_state_dict(state["dynamics_optim"])
