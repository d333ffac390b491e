"""One PEARL gradient step (oyster's `_take_step`), with room for transferred transitions.

Order and losses follow the reference: encoder + twin Q step on the Q loss plus
kl_lambda·KL, then V towards min Q(s, ã) − log π(ã) with the *updated* Q, soft target
update, then the policy. The step is split in two so that nothing runs inside it but the
update itself: `infer_latents` samples the meta-batch's z from the posterior, the caller
computes whatever needs those z (the transfer component's critic rows, under z detached),
and `update` takes the batch, the latents and the transferred rows as tensors and returns
tensor metrics. Transferred rows join the Q loss with the targets they carry and, by
default (`transfer_losses: all`), the V and policy losses on their states under their
slot's z, as Generalized Hindsight trains relabelled copies on every SAC loss;
`transfer_losses: critic` keeps them to the Q loss.

Gradient norms (`grad/*`) are measured after each backward pass, before the optimiser
step; they read the gradients and change nothing.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import torch

from drat_cli.api import TransferRows
from drat_cli.bases.pearl.agent import PearlAgent
from drat_cli.bases.pearl.backprop import (
    PosteriorPass,
    mlp_backward,
    mlp_forward,
    mlp_layers,
    policy_backward,
    policy_forward,
    policy_params,
    posterior_backward,
    posterior_forward,
    twin_q_backward,
    twin_q_params,
)
from drat_cli.bases.pearl.networks import kl_to_standard_normal

TRANSFER_LOSSES = ("all", "critic")


@dataclass
class TaskLatents:
    """The meta-batch's posterior q(z | c) per slot and one sample z from it (with gradient
    to the encoder)."""

    mean: torch.Tensor  # [S, latent]
    var: torch.Tensor  # [S, latent]
    z: torch.Tensor  # [S, latent]
    passed: PosteriorPass | None = None  # what the encoder's backward pass needs


def make_adam(params: Iterable[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # fused Adam unavailable for this build / device
        return torch.optim.Adam(params, lr=lr, foreach=True)


class PearlLearner:
    """Optimisers and the update rule; owns no data."""

    def __init__(
        self,
        agent: PearlAgent,
        *,
        policy_lr: float,
        qf_lr: float,
        vf_lr: float,
        context_lr: float,
        discount: float,
        reward_scale: float,
        kl_lambda: float,
        soft_target_tau: float,
        policy_mean_reg_weight: float,
        policy_std_reg_weight: float,
        transfer_losses: str = "all",
    ) -> None:
        if transfer_losses not in TRANSFER_LOSSES:
            raise ValueError(f"transfer_losses must be one of {TRANSFER_LOSSES}")
        self.agent = agent
        self.transfer_all_losses = transfer_losses == "all"
        self.discount = float(discount)
        self.reward_scale = float(reward_scale)
        self.kl_lambda = float(kl_lambda)
        self.tau = float(soft_target_tau)
        self.mean_reg = float(policy_mean_reg_weight)
        self.std_reg = float(policy_std_reg_weight)
        self.optimizers = {
            "policy": make_adam(agent.policy.parameters(), policy_lr),
            "qf": make_adam(agent.qf.parameters(), qf_lr),
            "vf": make_adam(agent.vf.parameters(), vf_lr),
            "context": make_adam(agent.encoder.parameters(), context_lr),
        }
        # each group's parameters in the order its backward pass returns gradients
        self._params: dict[str, list[torch.Tensor]] = {
            "policy": policy_params(agent.policy),
            "qf": twin_q_params(agent.qf),
            "vf": [p for layer in mlp_layers(agent.vf) for p in layer],
            "context": [p for layer in mlp_layers(agent.encoder.net) for p in layer],
        }
        for name, params in self._params.items():
            listed = {id(p) for g in self.optimizers[name].param_groups for p in g["params"]}
            assert listed == {id(p) for p in params}, name
        # per group, once its optimiser has state: (exp_avgs, exp_avg_sqs, steps), see _step
        self._adam_state: dict[str, tuple[list[torch.Tensor], ...]] = {}
        self._vf_layers = mlp_layers(agent.vf)
        self._target_layers = mlp_layers(agent.target_vf)
        self._target_params: list[torch.Tensor] = [
            p for layer in self._target_layers for p in layer
        ]
        # the first Q layer's input is [obs, action, z]: the rows of w0 each gradient reads
        o, a = agent.obs_dim, agent.action_dim
        self._action_columns = slice(o, o + a)
        self._z_columns = slice(o + a, o + a + agent.latent_dim)

    def infer_latents(self, context: torch.Tensor, generator: torch.Generator) -> TaskLatents:
        """z ~ q(z | context) for each slot of context `[S, L, ctx]`, keeping what the
        encoder's backward pass in `update` needs."""
        with torch.no_grad():
            mean, var, z, passed = posterior_forward(self.agent.encoder, context, generator)
        return TaskLatents(mean, var, z, passed)

    @torch.no_grad()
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
        The gradients are bases/pearl/backprop.py's, formed without autograd.
        """
        if latents.passed is None:
            raise ValueError("update needs latents from PearlLearner.infer_latents")
        agent = self.agent
        mean, var, z = latents.mean, latents.var, latents.z
        n_tasks, b = obs.shape[:2]
        n_own = n_tasks * b
        task_z = z.unsqueeze(1).expand(n_tasks, b, z.shape[-1]).reshape(n_own, -1)
        obs = obs.reshape(n_own, -1)
        action = action.reshape(n_own, -1)
        next_obs = next_obs.reshape(n_own, -1)
        reward = reward.reshape(-1)
        terminal = terminal.reshape(-1).to(obs.dtype)

        has_transfer = transfer is not None and len(transfer) > 0
        # the states V and the policy learn on: the batch's, plus transferred ones
        pi_obs, pi_z = obs, task_z
        if transfer is not None and has_transfer and self.transfer_all_losses:
            pi_obs = torch.cat([obs, transfer.obs])
            pi_z = torch.cat([task_z, z[transfer.slot]])
        pi_in = torch.cat([pi_obs, pi_z], dim=-1)
        new_action, pre_tanh, log_pi, pi_mean, pi_log_std, pi_pass = policy_forward(
            agent.policy, pi_in, generator
        )

        q_in = torch.cat([obs, action, task_z], dim=-1)
        target_v, _ = mlp_forward(torch.cat([next_obs, task_z], dim=-1), self._target_layers)
        q_target = self.reward_scale * reward + (1.0 - terminal) * self.discount * target_v[:, 0]
        if transfer is not None and has_transfer:
            z_t = z[transfer.slot]
            q_in = torch.cat([q_in, torch.cat([transfer.obs, transfer.action, z_t], dim=-1)])
            q_target = torch.cat([q_target, transfer.target.to(q_target.dtype)])
        q_pred, q_acts = agent.qf.forward_saving(q_in)
        err = q_pred - q_target
        n_q = q_target.shape[0]
        if transfer is not None and has_transfer and transfer.weight is not None:
            # `target.weighting: loss`: each transferred row's squared error times its
            # weight (w_d / mean_slot(w_d), clipped), own rows 1, over the same row count
            row_w = torch.cat([q_target.new_ones(n_own), transfer.weight.to(q_target)])
            qf_loss = (row_w * err * err).mean(-1).sum()
            g_q = err * row_w * (2.0 / n_q)
        else:
            qf_loss = (err * err).mean(-1).sum()
            g_q = err * (2.0 / n_q)
        kl = kl_to_standard_normal(mean, var)

        # the Q loss's gradients: Q's weights, and z through the first layer's z columns,
        # summed over each slot's rows before the product with those columns
        qf_grads, g_first = twin_q_backward(agent.qf, g_q, q_acts)
        assert qf_grads is not None
        per_slot = g_first[:n_own].view(n_tasks, b, -1).sum(1)
        if transfer is not None and has_transfer:
            per_slot = per_slot.index_add(0, transfer.slot, g_first[n_own:])
        g_z = torch.mm(per_slot, agent.qf.w0[self._z_columns].t())
        context_grads = posterior_backward(
            agent.encoder, latents.passed, mean, var, g_z, self.kl_lambda
        )
        qf_norm, context_norm = self._step("qf", qf_grads), self._step("context", context_grads)

        # V towards min Q(s, ã) − log π(ã) with the updated Q, and the policy's loss; V's
        # and the policy's parameters are disjoint, and V's target is a constant
        n_pi = pi_in.shape[0]
        v_pred, v_acts = mlp_forward(pi_in, self._vf_layers)
        q_pi, q_pi_acts = agent.qf.forward_saving(torch.cat([pi_obs, new_action, pi_z], dim=-1))
        q_new, q_argmin = q_pi.min(dim=0)
        v_target = q_new - log_pi
        v_err = v_pred[:, 0] - v_target
        vf_loss = (v_err * v_err).mean()
        n_a = pi_mean.shape[-1]
        policy_loss = (log_pi - q_new).mean()
        policy_loss = policy_loss + self.mean_reg * (pi_mean * pi_mean).mean()
        policy_loss = policy_loss + self.std_reg * (pi_log_std * pi_log_std).mean()

        vf_grads = mlp_backward((v_err * (2.0 / n_pi)).unsqueeze(-1), v_acts, self._vf_layers)
        # ∂(−mean Q_min)/∂Q_k: −1/n on the rows where Q_k is the minimum
        g_q_pi = torch.zeros_like(q_pi).scatter_(0, q_argmin.unsqueeze(0), -1.0 / n_pi)
        _, g_first_pi = twin_q_backward(agent.qf, g_q_pi, q_pi_acts, weights=False)
        g_action = torch.mm(g_first_pi, agent.qf.w0[self._action_columns].t())
        policy_grads = policy_backward(
            agent.policy,
            pi_pass,
            new_action,
            pre_tanh,
            pi_log_std,
            g_log_prob=1.0 / n_pi,
            g_action=g_action,
            g_mean_extra=pi_mean * (2.0 * self.mean_reg / (n_pi * n_a)),
            g_log_std_extra=pi_log_std * (2.0 * self.std_reg / (n_pi * n_a)),
        )
        vf_norm = self._step("vf", vf_grads)
        torch._foreach_lerp_(self._target_params, self._params["vf"], self.tau)
        policy_norm = self._step("policy", policy_grads)

        return {
            "loss/qf": qf_loss,
            "loss/vf": vf_loss,
            "loss/policy": policy_loss,
            "loss/kl": kl,
            "q/mean": q_pred.mean(),
            "z/var_mean": var.mean(),
            "grad/qf_norm": qf_norm,
            "grad/context_norm": context_norm,
            "grad/vf_norm": vf_norm,
            "grad/policy_norm": policy_norm,
        }

    def _step(self, name: str, grads: list[torch.Tensor]) -> torch.Tensor:
        """Adam on group `name` with these gradients (in `self._params[name]`'s order);
        returns their 2-norm, before the step.

        The first step of a group (and the first after `load_state_dict`) runs the
        optimiser's own `step`, which creates its state; later ones call the same fused
        kernel on that state directly, without `Optimizer.step`'s per-call bookkeeping
        (a tenth of a millisecond a group, several percent of a `cpu`-preset step)."""
        params = self._params[name]
        for p, g in zip(params, grads, strict=True):
            p.grad = g
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)))
        opt = self.optimizers[name]
        state = self._adam_state.get(name)
        if state is None:
            opt.step()
            group = opt.param_groups[0]
            if group.get("fused") and not group["amsgrad"] and not group["maximize"]:
                states = [opt.state[p] for p in params]
                self._adam_state[name] = tuple(
                    [st[key] for st in states] for key in ("exp_avg", "exp_avg_sq", "step")
                )
            return norm
        group = opt.param_groups[0]
        beta1, beta2 = group["betas"]
        exp_avgs, exp_avg_sqs, steps = state
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            params,
            grads,
            exp_avgs,
            exp_avg_sqs,
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )
        return norm

    def state_dict(self) -> dict[str, Any]:
        return {name: o.state_dict() for name, o in self.optimizers.items()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name, o in self.optimizers.items():
            o.load_state_dict(state[name])
        self._adam_state.clear()  # the loaded state tensors replace the cached ones
