"""PEARL's critic as the transfer component and the relabelers see it (api.WindowCritic):
values of windows under given latents, utilities of trajectories under tasks, start states
and own-task context, all without gradient. It holds the networks, the buffers and the
random streams it needs, never the base. The networks run where they live (`run.device`);
window values go back to the device their windows came from (the transfer component's,
the same one), the relabelers' arrays to numpy on the host."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from drat_cli.api import WindowValues
from drat_cli.bases.pearl.agent import PearlAgent
from drat_cli.bases.pearl.networks import tanh_gaussian_log_prob
from drat_cli.buffers import EpisodeSubset, TaskBuffers
from drat_cli.device import to_device

CONTEXT_FIELDS = ("obs", "action", "reward", "next_obs")


class PearlCritic:
    behaviour_is_policy = False  # off-policy replay: log π is recomputed under each z

    def __init__(
        self,
        agent: PearlAgent,
        replay: TaskBuffers,
        encoder_buffer: EpisodeSubset,
        rng: np.random.Generator,
        generator: torch.Generator,
        *,
        discount: float,
        reward_scale: float,
        reward_field: str,
        embedding_batch_size: int,
    ) -> None:
        self.agent = agent
        self.replay = replay
        self.encoder_buffer = encoder_buffer
        self.rng = rng
        self.gen = generator
        self.discount = float(discount)
        self.reward_scale = float(reward_scale)
        self.reward_field = reward_field
        self.embedding_batch_size = int(embedding_batch_size)

    # -- for the transfer component -------------------------------------------------------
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
        """V, min Q, V̄(s') and log π of `[B, H]` windows, window b under latent `z[b]`
        (PEARL's values read nothing of the window's other fields); returned on `obs`'s
        device."""
        del window
        agent = self.agent
        dev, home = self.device, obs.device
        obs, action, pre_tanh_action = obs.to(dev), action.to(dev), pre_tanh_action.to(dev)
        next_obs, z = next_obs.to(dev), z.to(dev)
        B, H = obs.shape[:2]
        zz = z[:, None, :].expand(B, H, z.shape[-1]).reshape(B * H, -1)
        o = obs.reshape(B * H, -1)
        nxt = next_obs.reshape(B * H, -1)
        v_target_next = agent.target_vf(torch.cat([nxt, zz], -1)).view(B, H)
        if needs_critic:
            v_both = agent.vf(torch.cat([torch.cat([o, nxt]), torch.cat([zz, zz])], -1))
            v_both = v_both.view(2, B, H)
            q = agent.qf(torch.cat([o, action.reshape(B * H, -1), zz], -1))
            q = q.min(0).values.view(B, H)
            mean, log_std = agent.policy.distribution(torch.cat([o, zz], -1))
            log_pi = tanh_gaussian_log_prob(pre_tanh_action.reshape(B * H, -1), mean, log_std)
            log_pi = log_pi.view(B, H)
            v, v_next = v_both[0], v_both[1]
        else:
            v = v_next = q = log_pi = torch.zeros(B, H, device=dev)
        return WindowValues(
            v=v.to(home),
            q=q.to(home),
            v_next=v_next.to(home),
            v_target_next=v_target_next.to(home),
            log_pi=log_pi.to(home),
        )

    def context_fields(self, task_ids: np.ndarray, n: int) -> dict[str, torch.Tensor]:
        """n context transitions per task from the encoder buffers (family reward)."""
        return self.encoder_buffer.sample(task_ids, int(n), self.gen, names=CONTEXT_FIELDS)

    @property
    def device(self) -> torch.device:
        return self.agent.vf.last.weight.device

    def context(self, task_ids: np.ndarray) -> torch.Tensor:
        """Context [k, embedding_batch_size, ctx] from the encoder buffers, on the device."""
        b = to_device(self.context_fields(task_ids, self.embedding_batch_size), self.device)
        return self.agent.context_rows(b["obs"], b["action"], b["reward"], b["next_obs"])

    @torch.no_grad()
    def infer_z(self, task_ids: np.ndarray) -> torch.Tensor:
        return self._infer_z(task_ids).cpu()

    def _infer_z(self, task_ids: np.ndarray) -> torch.Tensor:
        return self.agent.sample_z(self.context(task_ids), None, self.gen)

    # -- for relabelers (api.CriticView) ---------------------------------------------------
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
        """mean_s0 min(Q1, Q2)(s0, a ~ π(·|s0, z), z), z ~ q(z | context), per candidate."""
        agent = self.agent

        dev = self.device

        def f(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x), dtype=torch.float32).to(dev)

        ctx = agent.context_rows(f(obs), f(action), f(reward), f(next_obs))
        mask_t = torch.as_tensor(np.asarray(mask, dtype=bool)).to(dev)
        z = agent.sample_z(ctx, mask_t, self.gen)
        s0 = f(start_obs)
        k, s = s0.shape[:2]
        zz = z[:, None, :].expand(k, s, z.shape[-1]).reshape(k * s, -1)
        s0 = s0.reshape(k * s, -1)
        a, _, _, _, _ = agent.policy(torch.cat([s0, zz], -1), self.gen)
        q = agent.qf(torch.cat([s0, a, zz], -1)).min(0).values
        return q.view(k, s).mean(-1).cpu().numpy().astype(np.float64)

    def start_obs(self, task_ids: np.ndarray, n: int) -> np.ndarray:
        """n start observations (first steps of stored trajectories) per task, with
        replacement; a task without a whole stored trajectory uses any of its states."""
        out = np.zeros((len(task_ids), n, self.agent.obs_dim), dtype=np.float32)
        for i, task in enumerate(np.asarray(task_ids)):
            starts = self.replay.episode_start_obs(int(task))
            if len(starts) == 0:
                starts = self.replay.task_view(int(task), ("obs",))["obs"]
            pick = self.rng.integers(0, len(starts), size=n)
            out[i] = starts[torch.from_numpy(pick)].numpy()
        return out

    @torch.no_grad()
    def start_values(
        self, task_ids: np.ndarray, start_obs: np.ndarray, kind: str = "q"
    ) -> np.ndarray:
        """[K, N]: V(s0_n, z_k), z_k ~ q(z | task k's own context), for AIR's advantages:
        `kind` q, min(Q1, Q2)(s0, tanh(μ(s0, z)), z) at the policy's deterministic action
        (Generalized Hindsight's); v, PEARL's value network V(s0, z)."""
        z = self._infer_z(np.asarray(task_ids))  # [K, latent]
        s0 = torch.as_tensor(np.asarray(start_obs), dtype=torch.float32).to(z.device)  # [N, d]
        k, n = z.shape[0], s0.shape[0]
        zz = z[:, None, :].expand(k, n, z.shape[-1]).reshape(k * n, -1)
        sz = torch.cat([s0.repeat(k, 1), zz], -1)
        if kind == "v":
            v = self.agent.vf(sz).view(k, n)
        else:
            mean, _ = self.agent.policy.distribution(sz)
            q = self.agent.qf(torch.cat([s0.repeat(k, 1), torch.tanh(mean), zz], -1))
            v = q.min(0).values.view(k, n)
        return v.cpu().numpy().astype(np.float64)

    def own_context(self, task_ids: np.ndarray, n: int) -> dict[str, np.ndarray]:
        b = self.context_fields(np.asarray(task_ids), int(n))
        return {k: v.numpy() for k, v in b.items()}
