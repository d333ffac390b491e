"""The autograd version of PEARL's update, as it ran until the hand-written backward passes
of src/drat_cli/bases/pearl/backprop.py replaced it: the reference those passes are checked
against (tests/test_pearl_backprop.py). Kept verbatim apart from the class around it."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.nn import functional as F

from drat_cli.api import TransferRows
from drat_cli.bases.pearl.learner import PearlLearner, TaskLatents
from drat_cli.bases.pearl.networks import kl_to_standard_normal


def grad_norms(*groups: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """`grad_norm` of each group, the per-tensor norms of all of them in one foreach call
    (the same numbers as one `grad_norm` a group)."""
    grads = [[p.grad for p in params if p.grad is not None] for params in groups]
    flat = [g for group in grads for g in group]
    norms = list(torch._foreach_norm(flat, 2.0)) if flat else []
    out, start = [], 0
    for group in grads:
        part = norms[start : start + len(group)]
        start += len(group)
        out.append(torch.linalg.vector_norm(torch.stack(part)) if part else torch.zeros(()))
    return out


class AutogradPearlLearner(PearlLearner):
    """PearlLearner with the autograd `infer_latents` and `update`."""

    def __init__(self, agent, **settings) -> None:
        super().__init__(agent, **settings)
        self._qf_params = list(agent.qf.parameters())
        self._encoder_params = list(agent.encoder.parameters())
        self._policy_params = list(agent.policy.parameters())
        self._vf_params = list(agent.vf.parameters())
        self._target_params = list(agent.target_vf.parameters())

    def infer_latents(self, context: torch.Tensor, generator: torch.Generator) -> TaskLatents:
        """z ~ q(z | context) for each slot of context `[S, L, ctx]`, with gradient."""
        mean, var = self.agent.encoder.posterior(context)
        z = mean + var.sqrt() * torch.randn(mean.shape, generator=generator).to(mean.device)
        return TaskLatents(mean, var, z)

    def update(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        terminal: torch.Tensor,
        latents: TaskLatents,
        generator: torch.Generator,
        transfer: TransferRows | None = None,
    ) -> dict[str, torch.Tensor]:
        """obs etc. `[S, b, ...]` for S task slots, their `latents`; returns metric tensors.

        `transfer` holds extra critic rows of slots `transfer.slot` with fixed targets.
        """
        agent = self.agent
        mean, var, z = latents.mean, latents.var, latents.z
        n_tasks, b = obs.shape[:2]
        task_z = z.unsqueeze(1).expand(n_tasks, b, z.shape[-1]).reshape(n_tasks * b, -1)
        task_z_d = task_z.detach()
        obs = obs.reshape(n_tasks * b, -1)
        action = action.reshape(n_tasks * b, -1)
        next_obs = next_obs.reshape(n_tasks * b, -1)
        reward = reward.reshape(-1)
        terminal = terminal.reshape(-1).to(obs.dtype)

        has_transfer = transfer is not None and len(transfer) > 0
        # the states V and the policy learn on: the batch's, plus transferred ones
        pi_obs, pi_z = obs, task_z_d
        if transfer is not None and has_transfer and self.transfer_all_losses:
            pi_obs = torch.cat([obs, transfer.obs])
            pi_z = torch.cat([task_z_d, z[transfer.slot].detach()])
        pi_in = torch.cat([pi_obs, pi_z], dim=-1)
        new_action, _, log_pi, pi_mean, pi_log_std = agent.policy(pi_in, generator)

        q_in = torch.cat([obs, action, task_z], dim=-1)
        with torch.no_grad():
            target_v = agent.target_vf(torch.cat([next_obs, task_z_d], dim=-1)).squeeze(-1)
            q_target = self.reward_scale * reward + (1.0 - terminal) * self.discount * target_v
        if transfer is not None and has_transfer:
            z_t = z[transfer.slot]
            q_in = torch.cat([q_in, torch.cat([transfer.obs, transfer.action, z_t], dim=-1)])
            q_target = torch.cat([q_target, transfer.target.to(q_target.dtype)])
        q_pred = agent.qf(q_in)
        if transfer is not None and has_transfer and transfer.weight is not None:
            # `target.weighting: loss`: each transferred row's squared error times its
            # weight (w_d / mean_slot(w_d), clipped), own rows 1, over the same row count
            row_w = torch.cat([q_target.new_ones(n_tasks * b), transfer.weight.to(q_target)])
            qf_loss = (row_w * (q_pred[0] - q_target) ** 2).mean() + (
                row_w * (q_pred[1] - q_target) ** 2
            ).mean()
        else:
            qf_loss = F.mse_loss(q_pred[0], q_target) + F.mse_loss(q_pred[1], q_target)
        kl = kl_to_standard_normal(mean, var)

        opt = self.optimizers
        opt["context"].zero_grad(set_to_none=True)
        opt["qf"].zero_grad(set_to_none=True)
        (qf_loss + self.kl_lambda * kl).backward()
        qf_norm, context_norm = grad_norms(self._qf_params, self._encoder_params)
        opt["qf"].step()
        opt["context"].step()

        v_pred = agent.vf(pi_in).squeeze(-1)
        for p in self._qf_params:
            p.requires_grad_(False)
        try:
            q_new = agent.qf(torch.cat([pi_obs, new_action, pi_z], dim=-1)).min(dim=0).values
        finally:
            for p in self._qf_params:
                p.requires_grad_(True)
        v_target = (q_new - log_pi).detach()
        vf_loss = F.mse_loss(v_pred, v_target)
        policy_loss = (log_pi - q_new).mean()
        policy_loss = policy_loss + self.mean_reg * (pi_mean**2).mean()
        policy_loss = policy_loss + self.std_reg * (pi_log_std**2).mean()
        # V's and the policy's graphs share no parameter and V's target is detached, so one
        # backward pass through both gives each exactly its own loss's gradients; V steps
        # (and V̄ follows) before the policy, as in the reference, neither reading the other
        opt["vf"].zero_grad(set_to_none=True)
        opt["policy"].zero_grad(set_to_none=True)
        (vf_loss + policy_loss).backward()
        vf_norm, policy_norm = grad_norms(self._vf_params, self._policy_params)
        opt["vf"].step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._vf_params, self.tau)
        opt["policy"].step()

        return {
            "loss/qf": qf_loss.detach(),
            "loss/vf": vf_loss.detach(),
            "loss/policy": policy_loss.detach(),
            "loss/kl": kl.detach(),
            "q/mean": q_pred.detach().mean(),
            "z/var_mean": var.detach().mean(),
            "grad/qf_norm": qf_norm,
            "grad/context_norm": context_norm,
            "grad/vf_norm": vf_norm,
            "grad/policy_norm": policy_norm,
        }
