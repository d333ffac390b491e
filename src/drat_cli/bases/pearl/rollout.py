"""Batched rollouts: every slot of a VecEnv runs its own task, one policy forward per step.

Each slot works through a list of phases (steps to collect, how z is chosen, where the
paths go), exactly as oyster's `collect_data` does per task, but all slots advance
together. A slot's trajectory is stored when it ends (terminal or max_path_length), and
z is refreshed per slot at trajectory ends, so the per-task semantics are oyster's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

# z source of a phase
PRIOR = "prior"  # z ~ N(0, I) for every trajectory
POSTERIOR = (
    "posterior"  # first trajectory from the prior, then z ~ q(z | context from the enc buffer)
)
ONLINE = "online"  # evaluation: z from the context accumulated in this rollout itself


@dataclass(frozen=True)
class Phase:
    steps: int
    z_mode: str
    to_encoder: bool = True  # add paths to the encoder buffer too


@dataclass
class SlotTrace:
    """Per-slot record of finished trajectories (evaluation needs the returns)."""

    returns: list[list[float]]
    steps: np.ndarray


@torch.inference_mode()  # nothing of a rollout is differentiated: the cheapest dispatch
def run_phases(
    env,
    agent,
    task_ids: np.ndarray,
    phases: list[Phase],
    rng: np.random.Generator,
    generator: torch.Generator,
    max_path_length: int,
    deterministic: bool,
    on_path: Callable[[int, dict[str, np.ndarray], Phase], None] | None = None,
    sample_context: Callable[[np.ndarray], torch.Tensor] | None = None,
    num_exp_traj: int = 1,
    context_reward: str = "reward",
    use_next_obs: bool = False,
    return_key: str = "reward",
) -> SlotTrace:
    """Run `phases` on slots 0..len(task_ids)-1 of `env`; the other slots idle.

    `on_path(slot, path, phase)` receives each finished trajectory as numpy arrays.
    `sample_context(task_ids) -> [k, L, ctx]` draws encoder-buffer context for POSTERIOR.
    For ONLINE, the posterior is re-inferred from the rollout's own accumulated context
    after every trajectory once `num_exp_traj` trajectories are done (oyster's eval).
    """
    n_active = len(task_ids)
    n = env.n
    if n_active > n:
        raise ValueError(f"{n_active} tasks for {n} environment slots")
    slot_tasks = np.zeros(n, dtype=np.int64)
    slot_tasks[:n_active] = task_ids
    env.set_tasks(slot_tasks)
    obs, state = env.reset(rng)

    phase_idx = np.zeros(n, dtype=np.int64)
    phase_steps = np.zeros(n, dtype=np.int64)
    active = np.zeros(n, dtype=bool)
    active[:n_active] = len(phases) > 0
    latent = agent.latent_dim
    z = torch.zeros((n, latent))
    z[:n_active] = torch.randn((n_active, latent), generator=generator)

    max_ctx = sum(p.steps for p in phases) + max_path_length
    online_ctx = None
    online_len = np.zeros(n, dtype=np.int64)
    if any(p.z_mode == ONLINE for p in phases):
        online_ctx = torch.zeros((n, max_ctx, agent.context_dim))
    trajs_done = np.zeros(n, dtype=np.int64)

    horizon = max_path_length
    obs_dim, act_dim, state_dim = obs.shape[-1], agent.action_dim, state.shape[-1]
    buf = {
        "obs": np.zeros((n, horizon, obs_dim), np.float32),
        "action": np.zeros((n, horizon, act_dim), np.float32),
        "pre_tanh_action": np.zeros((n, horizon, act_dim), np.float32),
        "next_obs": np.zeros((n, horizon, obs_dim), np.float32),
        "state": np.zeros((n, horizon, state_dim)),
        "next_state": np.zeros((n, horizon, state_dim)),
        "reward": np.zeros((n, horizon), np.float32),
        "dense_reward": np.zeros((n, horizon), np.float32),
        "terminal": np.zeros((n, horizon), bool),
        "behaviour_logp": np.zeros((n, horizon), np.float32),
    }
    # log π's per-step inputs (`PearlAgent.act_parts`); behaviour_logp is filled from them
    # for the slots whose trajectory ends, in one batched call
    parts = np.zeros((n, horizon, 3 * act_dim), np.float32)
    # flat views `[n * horizon, ...]`: one 1-d index per step writes every field
    flat = {k: v.reshape(n * horizon, *v.shape[2:]) for k, v in buf.items()}
    flat_parts = parts.reshape(n * horizon, 3 * act_dim)
    t = np.zeros(n, dtype=np.int64)
    returns: list[list[float]] = [[] for _ in range(n)]
    rows = np.arange(n)
    row_start = rows * horizon

    weights = agent.policy_weights()
    dev = weights[0][0].device  # the networks' device; z, context and buffers stay here
    on_cpu = dev.type == "cpu"
    while np.count_nonzero(active):  # count_nonzero: a quarter of .any()'s cost on slots
        obs_t = torch.from_numpy(obs.astype(np.float32, copy=False))
        if on_cpu:
            action, pre_tanh, step_parts = agent.act_parts(
                obs_t, z, deterministic, generator, weights
            )
        else:
            out_dev = agent.act_parts(obs_t.to(dev), z.to(dev), deterministic, generator, weights)
            action, pre_tanh, step_parts = (x.cpu() for x in out_dev)
        action_np = action.numpy()
        out = env.step(action_np.astype(np.float64), active)  # finished slots are not simulated
        at = row_start + t
        flat["obs"][at] = obs
        flat["action"][at] = action_np
        flat["pre_tanh_action"][at] = pre_tanh.numpy()
        flat["next_obs"][at] = out.obs
        flat["state"][at] = state
        flat["next_state"][at] = out.state
        flat["reward"][at] = out.reward
        flat["dense_reward"][at] = out.dense_reward
        flat["terminal"][at] = out.terminated
        flat_parts[at] = step_parts.numpy()
        if online_ctx is not None:
            ctx_rows = agent.context_rows(
                obs_t,
                action,
                torch.from_numpy(np.asarray(getattr(out, context_reward), dtype=np.float32)),
                torch.from_numpy(out.obs.astype(np.float32, copy=False)),
            )
            take = active & (online_len < max_ctx)
            online_ctx[rows[take], online_len[take]] = ctx_rows[take]
            online_len[take] += 1
        t = t + active  # idle slots stay at 0
        obs, state = out.obs, out.state
        ended = active & (out.terminated | (t >= horizon))
        if np.count_nonzero(ended):
            ended_slots = np.flatnonzero(ended)
            width = int(t[ended_slots].max())
            logp = agent.log_prob_of(
                torch.from_numpy(buf["pre_tanh_action"][ended_slots, :width]),
                torch.from_numpy(parts[ended_slots, :width]),
            )
            buf["behaviour_logp"][ended_slots, :width] = logp.numpy()
            need_prior, need_post, need_online = [], [], []
            for s in ended_slots:
                length = int(t[s])
                phase = phases[phase_idx[s]]
                path = {k: v[s, :length] for k, v in buf.items()}
                returns[s].append(float(path[return_key].sum()))
                if on_path is not None:
                    on_path(int(s), path, phase)
                phase_steps[s] += length
                trajs_done[s] += 1
                t[s] = 0
                if phase_steps[s] >= phase.steps:
                    phase_idx[s] += 1
                    phase_steps[s] = 0
                    if phase_idx[s] >= len(phases):
                        active[s] = False
                        continue
                    phase = phases[phase_idx[s]]
                    need_prior.append(s)  # a new phase starts from the prior (clear_z)
                    continue
                if phase.z_mode == PRIOR or (
                    phase.z_mode == ONLINE and trajs_done[s] < num_exp_traj
                ):
                    need_prior.append(s)  # oyster resamples z from the prior per trajectory
                elif phase.z_mode == POSTERIOR:
                    need_post.append(s)
                else:
                    need_online.append(s)
            if need_prior:
                idx = torch.as_tensor(need_prior)
                z[idx] = torch.randn((len(need_prior), latent), generator=generator)
            if need_post:
                assert sample_context is not None, "POSTERIOR phases need sample_context"
                ctx = sample_context(slot_tasks[need_post])
                z[torch.as_tensor(need_post)] = agent.sample_z(ctx, None, generator).cpu()
            if need_online:
                assert online_ctx is not None
                lens = online_len[need_online]
                width = int(lens.max())
                ctx = online_ctx[torch.as_tensor(need_online), :width]
                mask = torch.arange(width)[None, :] < torch.from_numpy(lens)[:, None]
                z_new = agent.sample_z(ctx.to(dev), mask.to(dev), generator)
                z[torch.as_tensor(need_online)] = z_new.cpu()
            resets = np.flatnonzero(ended & active)
            if len(resets):
                obs, state = env.reset(rng, resets)
    return SlotTrace(returns=returns[:n_active], steps=phase_steps[:n_active])
