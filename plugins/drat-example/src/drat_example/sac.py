"""`sac`: a skeleton meta-RL base, plain SAC without task inference, with sample transfer.

The smallest real base: one soft actor-critic (Haarnoja et al. 2018, the form with a state
value network V and its target V̄ that PEARL uses) trained on every train task's data, and
DRaT's sample transfer (`SampleTransfer`) mixing relabelled trajectories of other tasks
into each task's critic batch with the value target's targets. It infers nothing about the
task: its latent z has size 0, so a meta-batch slot of task j differs from one of task k
only by the data in it, and transferred rows are data augmentation with relabelled
rewards. A real meta-RL base replaces `infer_z` (and the networks' inputs) with its task
inference; everything else stays as it is here.

It imports nothing of drat but `drat_cli.plugin`, the public API. docs/plugins.md ("A
base") walks through it: the `Config`, the store, collection, one iteration, the
`WindowCritic`, evaluation, and the state a resume needs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from drat_cli.plugin import (
    Backend,
    Relabeler,
    SampleTransfer,
    TaskBuffers,
    TaskFamily,
    TransferMode,
    TransferRows,
    TransferSettings,
    ValueTarget,
    WindowValues,
    evaluation_generator,
    evaluation_result,
    evaluation_tasks,
    load_streams_state,
    randn_like_on,
    random_streams,
    resolve_device,
    streams_state,
    to_device,
    transition_fields,
)

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


# -- 1. the config: every key under `base:`, with its default ---------------------------
@dataclass
class SACConfig:
    """Keys under `base:` for `sac`. The sample transfer's own settings are the run
    config's `transfer:` section (`TransferSettings`); this base's defaults for some of
    them are `SAC.transfer_defaults`."""

    name: str = "sac"
    hidden: list[int] = field(default_factory=lambda: [128, 128])  # every network's layers
    meta_batch: int = 8  # task slots per gradient step (drawn with replacement)
    batch_size: int = 128  # own transitions per slot
    num_initial_episodes: int = 4  # per train task, before iteration 0
    num_tasks_sample: int = 4  # train tasks collected on per iteration, one episode each
    num_train_steps_per_itr: int = 100
    num_evals: int = 2  # evaluation episodes per task
    discount: float = 0.99
    soft_target_tau: float = 0.005
    lr: float = 3e-4  # Adam, every network
    alpha: float = 0.2  # entropy temperature (fixed)
    reward_scale: float = 1.0  # the critic learns reward_scale · the family's reward
    replay_buffer_size: int = 100_000  # transitions per task

    RANGES: ClassVar[dict[str, str]] = {
        **dict.fromkeys(
            (
                "hidden",
                "meta_batch",
                "batch_size",
                "num_initial_episodes",
                "num_tasks_sample",
                "num_evals",
            ),
            ">= 1",
        ),
        **dict.fromkeys(("num_train_steps_per_itr", "alpha"), ">= 0"),
        **dict.fromkeys(("lr", "reward_scale"), "> 0"),
        "discount": "[0, 1]",
        "soft_target_tau": "(0, 1]",
        "replay_buffer_size": ">= horizon",
    }


DISPLAY = ("loss/qf", "loss/vf", "loss/policy")


# -- 2. the networks --------------------------------------------------------------------
def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), nn.ReLU()]
        in_dim = h
    return nn.Sequential(*layers, nn.Linear(in_dim, out_dim))


def tanh_gaussian_log_prob(
    u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """log π(tanh(u)) of pre-tanh actions `u[..., A]` under N(mean, exp(log_std)²), `[...]`."""
    normal = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - HALF_LOG_2PI
    # log(1 − tanh(u)²), computed stably
    squash = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (normal - squash).sum(-1)


class Networks(nn.Module):
    """The tanh-Gaussian policy, twin Q, V and the target V̄, none conditioned on a task."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.policy = mlp(obs_dim, hidden, 2 * action_dim)
        self.qf1 = mlp(obs_dim + action_dim, hidden, 1)
        self.qf2 = mlp(obs_dim + action_dim, hidden, 1)
        self.vf = mlp(obs_dim, hidden, 1)
        self.target_vf = mlp(obs_dim, hidden, 1)
        self.target_vf.load_state_dict(self.vf.state_dict())

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.policy(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator, deterministic: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action in [-1, 1], pre-tanh action, log π) for `obs[n, obs_dim]`; the noise is
        drawn from the CPU generator and moved (reproducible on cpu)."""
        mean, log_std = self.distribution(obs)
        u = mean
        if not deterministic:
            u = mean + log_std.exp() * randn_like_on(mean.shape, generator, mean)
        return torch.tanh(u), u, tanh_gaussian_log_prob(u, mean, log_std)

    def q_min(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, action], -1)
        return torch.minimum(self.qf1(x), self.qf2(x)).squeeze(-1)


# -- 3. the critic the transfer component and the relabelers see -------------------------
class SACCritic:
    """The base's `WindowCritic` (and `CriticView`): its values on windows, start states and
    own-task context, without gradient. It holds the networks, the store and the base's
    random streams, never the base."""

    reward_field = "reward"  # the critic learns the family's reward
    behaviour_is_policy = False  # off-policy replay: log π is recomputed for stored actions

    def __init__(
        self,
        nets: Networks,
        store: TaskBuffers,
        rng: np.random.Generator,
        generator: torch.Generator,
        discount: float,
        reward_scale: float,
    ) -> None:
        self.nets = nets
        self.store = store
        self.rng = rng
        self.gen = generator
        self.discount = float(discount)
        self.reward_scale = float(reward_scale)

    @property
    def device(self) -> torch.device:
        return next(self.nets.parameters()).device

    @torch.no_grad()
    def window_values(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        pre_tanh_action: torch.Tensor,
        next_obs: torch.Tensor,
        z: torch.Tensor,
        needs_critic: bool,
        window: Mapping[str, torch.Tensor] | None = None,
    ) -> WindowValues:
        """V, min Q, V(s'), V̄(s') and log π of the stored actions, each `[B, H]`, on the
        windows' device (the transfer component's, which is the networks'). `z[B, 0]`: no
        task inference, so windows of every target task are valued alike."""
        del z, window
        nets, (B, H) = self.nets, obs.shape[:2]
        o, nxt = obs.reshape(B * H, -1), next_obs.reshape(B * H, -1)
        v_target_next = nets.target_vf(nxt).view(B, H)
        if not needs_critic:
            zeros = torch.zeros(B, H, device=obs.device)
            return WindowValues(zeros, zeros, zeros, v_target_next, zeros)
        mean, log_std = nets.distribution(o)
        u = pre_tanh_action.reshape(B * H, -1)
        return WindowValues(
            v=nets.vf(o).view(B, H),
            q=nets.q_min(o, action.reshape(B * H, -1)).view(B, H),
            v_next=nets.vf(nxt).view(B, H),
            v_target_next=v_target_next,
            log_pi=tanh_gaussian_log_prob(u, mean, log_std).view(B, H),
        )

    def infer_z(self, task_ids: np.ndarray) -> torch.Tensor:
        """`[K, 0]`: the latent of a base without task inference."""
        return torch.zeros(len(task_ids), 0)

    # what relabelers call (CriticView): AIR's advantages, HFR's utilities
    @torch.no_grad()
    def start_values(
        self, task_ids: np.ndarray, start_obs: np.ndarray, kind: str = "q"
    ) -> np.ndarray:
        """`[K, N]`: the value of s0_n, the same under every task (no task inference);
        `kind` q: min(Q1, Q2)(s0, π_det(s0)) (Generalized Hindsight's), v: V(s0)."""
        s0 = torch.as_tensor(np.asarray(start_obs), dtype=torch.float32).to(self.device)
        if kind == "q":
            a, _, _ = self.nets.sample(s0, self.gen, deterministic=True)
            v = self.nets.q_min(s0, a).cpu().numpy().astype(np.float64)
        else:
            v = self.nets.vf(s0).squeeze(-1).cpu().numpy().astype(np.float64)
        return np.broadcast_to(v, (len(task_ids), len(v))).copy()

    @torch.no_grad()
    def utility(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        mask: np.ndarray,
        start_obs: np.ndarray,
    ) -> np.ndarray:
        """`[K]`: mean over the S start states `[K, S, obs_dim]` of min Q(s0, a ~ π(s0)); the
        context is not read (no task inference)."""
        s0 = torch.as_tensor(np.asarray(start_obs), dtype=torch.float32).to(self.device)
        k, s = s0.shape[:2]
        flat = s0.reshape(k * s, -1)
        a, _, _ = self.nets.sample(flat, self.gen)
        return self.nets.q_min(flat, a).view(k, s).mean(-1).cpu().numpy().astype(np.float64)

    def start_obs(self, task_ids: np.ndarray, n: int) -> np.ndarray:
        """`[K, n, obs_dim]` first observations of stored episodes of each task."""
        out = []
        for task in np.asarray(task_ids):
            starts = self.store.episode_start_obs(int(task))
            if len(starts) == 0:
                starts = self.store.task_view(int(task), ("obs",))["obs"]
            pick = torch.from_numpy(self.rng.integers(0, len(starts), size=int(n)))
            out.append(starts[pick].numpy())
        return np.stack(out)

    def own_context(self, task_ids: np.ndarray, n: int) -> dict[str, np.ndarray]:
        """`n` transitions of each task's own data: obs, action, reward, next_obs."""
        names = ("obs", "action", "reward", "next_obs")
        b = self.store.sample(np.asarray(task_ids), int(n), self.gen, names=names)
        return {k: v.numpy() for k, v in b.items()}


# -- 4. the base ------------------------------------------------------------------------
class SAC:
    """The `sac` base. Built as `SAC(cfg, family, backend, relabeler, target)`, `cfg` the
    whole run config (its `base:` section is this base's `SACConfig`)."""

    Config = SACConfig
    name = "sac"
    draws_tasks_with_replacement = True  # a gradient step's task slots
    # the `transfer:` keys whose defaults differ here (smaller than PEARL's: a small base)
    transfer_defaults: ClassVar[dict[str, Any]] = {
        "batch_size": 32,  # transferred rows per meta-batch slot
        "dynamics_hidden": [64, 64],
        "dynamics_train_steps": 50,
        "dynamics_batch_size": 64,
    }

    def __init__(
        self,
        cfg: Any,
        family: TaskFamily,
        backend: Backend,
        relabeler: Relabeler,
        target: ValueTarget,
    ) -> None:
        c = cfg.base
        if TransferMode(relabeler.mode) is TransferMode.HINDSIGHT:
            raise ValueError(
                f"the sac base infers no task, so a hindsight relabeler "
                f"({relabeler.name}) has no goal to give it; use a TRANSFER or MOVE one."
            )
        self.c, self.family = c, family
        self.num_evals = int(c.num_evals)
        # every random number comes from these two streams (and they go into the checkpoint);
        # torch's global seed, set with them, initialises the networks
        self.rng, self.gen = random_streams(int(cfg.run.seed))
        self.device = resolve_device(str(cfg.run.device))
        hidden = tuple(int(h) for h in c.hidden)
        self.nets = Networks(family.obs_dim, family.action_dim, hidden).to(self.device)
        self.optim = {
            name: torch.optim.Adam(getattr(self.nets, name).parameters(), lr=float(c.lr))
            for name in ("policy", "qf1", "qf2", "vf")
        }
        # the one trajectory store: rows for the train tasks only (test tasks never collect)
        fields = transition_fields(family.obs_dim, family.state_dim, family.action_dim)
        self.store = TaskBuffers(
            len(family.tasks), fields, int(c.replay_buffer_size), tasks=family.train_ids
        )
        self.n_slots = max(int(c.num_tasks_sample), len(family.test_ids), 1)
        self.env = backend.make(family, self.n_slots)
        self.total_env_steps = 0
        self.critic = SACCritic(
            self.nets, self.store, self.rng, self.gen, float(c.discount), float(c.reward_scale)
        )
        self.transfer = SampleTransfer(
            relabeler,
            target,
            family,
            TransferSettings.from_config(cfg.transfer),
            generator=self.gen,
            device=self.device,
        )
        self.display = DISPLAY

    # -- collection ---------------------------------------------------------------------
    @torch.no_grad()
    def episodes(
        self,
        task_ids: np.ndarray,
        deterministic: bool,
        rng: np.random.Generator,
        gen: torch.Generator,
    ) -> list[dict[str, np.ndarray]]:
        """One episode of each task of `task_ids` (`n_slots` at a time), as paths of arrays
        `[L, ...]` named as the store's fields."""
        fam, env = self.family, self.env
        T, fields = fam.max_path_length, self.store.fields
        paths = []
        for start in range(0, len(task_ids), self.n_slots):
            chunk = np.asarray(task_ids[start : start + self.n_slots], dtype=np.int64)
            k = len(chunk)
            slot_tasks = np.zeros(env.n, dtype=np.int64)
            slot_tasks[:k] = chunk
            env.set_tasks(slot_tasks)
            obs, state = env.reset(rng)
            buf = {n: torch.zeros((k, T, *s), dtype=d).numpy() for n, (s, d) in fields.items()}
            length = np.zeros(k, dtype=np.int64)
            active = np.zeros(env.n, dtype=bool)
            active[:k] = True
            for t in range(T):
                live = np.flatnonzero(active[:k])
                if len(live) == 0:
                    break
                o = torch.as_tensor(obs[:k], dtype=torch.float32).to(self.device)
                a, u, logp = (x.cpu().numpy() for x in self.nets.sample(o, gen, deterministic))
                actions = np.zeros((env.n, fam.action_dim))
                actions[:k] = a
                out = env.step(actions, active)
                step = {
                    "obs": obs[:k],
                    "action": a,
                    "pre_tanh_action": u,
                    "next_obs": out.obs[:k],
                    "state": state[:k],
                    "next_state": out.state[:k],
                    "reward": out.reward[:k],
                    "dense_reward": out.dense_reward[:k],
                    "terminal": out.terminated[:k],
                    "behaviour_logp": logp,
                }
                for name, value in step.items():
                    buf[name][live, t] = np.asarray(value)[live]
                length[live] += 1
                active[:k] &= ~np.asarray(out.terminated[:k], dtype=bool)
                obs, state = out.obs, out.state
            paths += [{n: v[i, : length[i]] for n, v in buf.items()} for i in range(k)]
        return paths

    def collect(self, task_ids: np.ndarray) -> int:
        """One stochastic episode per task id into the store; the env steps taken."""
        steps = 0
        paths = self.episodes(task_ids, False, self.rng, self.gen)
        for task, path in zip(task_ids, paths, strict=True):
            self.store.add_path(int(task), path)
            steps += len(path["obs"])
        self.total_env_steps += steps
        return steps

    def initial_collection(self) -> dict[str, float]:
        ids = np.repeat(self.family.train_ids, int(self.c.num_initial_episodes))
        steps = self.collect(ids)
        self.transfer.initial_collection_done(self.store)  # a MOVE relabeler leaves it home
        return {"collect/steps": float(steps)}

    # -- one iteration ------------------------------------------------------------------
    def train_iteration(self, iteration: int) -> dict[str, float]:
        c, train_ids = self.c, self.family.train_ids
        k = min(int(c.num_tasks_sample), len(train_ids))
        tasks = self.rng.choice(train_ids, size=k, replace=False)
        out: dict[str, float] = {"collect/steps": float(self.collect(tasks))}
        # the sample transfer: p_ψ, D_j and w_d for this iteration (nothing without one)
        out.update(self.transfer.prepare(self.store, self.critic, self.rng, self.gen))
        sums: dict[str, float] = {}
        n_steps = int(c.num_train_steps_per_itr)
        for _ in range(n_steps):
            for key, value in self.gradient_step().items():
                sums[key] = sums.get(key, 0.0) + value
        out.update({key: v / max(n_steps, 1) for key, v in sums.items()})
        out.update(self.transfer.end_iteration(self.critic, self.rng))  # ρ_l, diagnostics
        return out

    def gradient_step(self) -> dict[str, float]:
        c, nets, opt = self.c, self.nets, self.optim
        slots = self.rng.choice(self.family.train_ids, size=int(c.meta_batch))
        names = ("obs", "action", "reward", "next_obs", "terminal")
        batch = self.store.sample(slots, int(c.batch_size), self.gen, names=names)
        batch = to_device(batch, self.device)
        S, b = batch["obs"].shape[:2]
        obs, action = batch["obs"].reshape(S * b, -1), batch["action"].reshape(S * b, -1)
        next_obs = batch["next_obs"].reshape(S * b, -1)
        not_done = 1.0 - batch["terminal"].reshape(-1).float()
        with torch.no_grad():
            q_target = float(c.reward_scale) * batch["reward"].reshape(-1) + (
                not_done * float(c.discount) * nets.target_vf(next_obs).squeeze(-1)
            )
        # transferred rows of the slots' tasks, with the value target's targets (fixed)
        z = torch.zeros(S, 0, device=self.device)
        rows: TransferRows | None = self.transfer.critic_rows(slots, z, self.critic, self.rng)
        q_obs, q_act, weight = obs, action, torch.ones_like(q_target)
        if rows is not None and len(rows):
            q_obs, q_act = torch.cat([obs, rows.obs]), torch.cat([action, rows.action])
            q_target = torch.cat([q_target, rows.target.to(q_target)])
            extra = rows.weight if rows.weight is not None else torch.ones(len(rows))
            weight = torch.cat([weight, extra.to(weight)])
        x = torch.cat([q_obs, q_act], -1)
        q1, q2 = nets.qf1(x).squeeze(-1), nets.qf2(x).squeeze(-1)
        qf_loss = (weight * ((q1 - q_target) ** 2 + (q2 - q_target) ** 2)).mean()
        opt["qf1"].zero_grad(set_to_none=True)
        opt["qf2"].zero_grad(set_to_none=True)
        qf_loss.backward()
        opt["qf1"].step()
        opt["qf2"].step()
        # V towards min Q(s, ã) − α log π(ã | s), the policy towards the updated Q
        new_action, _, log_pi = nets.sample(obs, self.gen)
        q_new = nets.q_min(obs, new_action)
        alpha = float(c.alpha)
        vf_loss = F.mse_loss(nets.vf(obs).squeeze(-1), (q_new - alpha * log_pi).detach())
        policy_loss = (alpha * log_pi - q_new).mean()
        opt["vf"].zero_grad(set_to_none=True)
        opt["policy"].zero_grad(set_to_none=True)
        (vf_loss + policy_loss).backward()  # disjoint parameters: one backward for both
        opt["vf"].step()
        opt["policy"].step()
        with torch.no_grad():
            tau = float(c.soft_target_tau)
            for p, tp in zip(nets.vf.parameters(), nets.target_vf.parameters(), strict=True):
                tp.lerp_(p, tau)
        return {
            "loss/qf": float(qf_loss.detach()),
            "loss/vf": float(vf_loss.detach()),
            "loss/policy": float(policy_loss.detach()),
            "q/mean": float(q1.detach().mean()),
            "transfer/rows": float(0 if rows is None else len(rows)),
        }

    # -- evaluation ---------------------------------------------------------------------
    def evaluate(
        self, split: str, episodes: int | None, rng: np.random.Generator
    ) -> dict[str, Any]:
        """The mean return of deterministic episodes on the tasks of `split`, drawing only
        from `rng` (never from the training streams)."""
        task_ids = evaluation_tasks(self.family, split, rng)
        repeats = self.num_evals if episodes is None else int(episodes)
        gen = evaluation_generator(rng)
        returns = np.zeros((repeats, len(task_ids)))
        for r in range(repeats):
            paths = self.episodes(task_ids, True, rng, gen)
            returns[r] = [float(p["reward"].sum()) for p in paths]
        return evaluation_result(split, task_ids, returns.mean(axis=0))

    # -- state ----------------------------------------------------------------------------
    def env_steps(self) -> int:
        return self.total_env_steps

    def state_dict(self, buffers: bool = True) -> dict[str, Any]:
        """The networks (all evaluation needs); with `buffers`, everything a resume needs:
        optimisers, the store, both random streams and the transfer component's state."""
        state: dict[str, Any] = {
            "nets": self.nets.state_dict(),
            "total_env_steps": self.total_env_steps,
        }
        if buffers:
            state.update(
                {
                    "optim": {k: o.state_dict() for k, o in self.optim.items()},
                    "store": self.store.state_dict(),
                    **streams_state(self.rng, self.gen),
                    "transfer": self.transfer.state_dict(),
                }
            )
        return state

    def load_state_dict(self, state: dict[str, Any], weights_only: bool = False) -> None:
        self.nets.load_state_dict(state["nets"])
        self.total_env_steps = int(state["total_env_steps"])
        if weights_only:
            return
        for k, o in self.optim.items():
            o.load_state_dict(state["optim"][k])
        self.store.load_state_dict(state["store"])
        load_streams_state(state, self.rng, self.gen)
        self.transfer.load_state_dict(state["transfer"])
