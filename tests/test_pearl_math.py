"""PEARL's pieces against hand-computed references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal, TanhTransform, TransformedDistribution, kl_divergence

from drat_cli.bases.pearl.agent import PearlAgent
from drat_cli.bases.pearl.learner import PearlLearner
from drat_cli.bases.pearl.networks import (
    MLP,
    TwinQ,
    kl_to_standard_normal,
    product_of_gaussians,
    tanh_gaussian_log_prob,
)

torch.set_default_dtype(torch.float32)


def test_product_of_gaussians_matches_hand_computation():
    mu = torch.tensor([[1.0, -2.0], [3.0, 0.0], [-1.0, 4.0]])  # 3 factors, latent 2
    var = torch.tensor([[1.0, 4.0], [2.0, 1.0], [0.5, 2.0]])
    mean, post_var = product_of_gaussians(mu, var)
    # dim 0: precisions 1, 0.5, 2 → var 1/3.5; mean (1*1 + 3*0.5 + -1*2)/3.5
    assert post_var[0].item() == pytest.approx(1 / 3.5)
    assert mean[0].item() == pytest.approx((1.0 + 1.5 - 2.0) / 3.5)
    # dim 1: precisions 0.25, 1, 0.5 → var 1/1.75; mean (-0.5 + 0 + 2)/1.75
    assert post_var[1].item() == pytest.approx(1 / 1.75)
    assert mean[1].item() == pytest.approx(1.5 / 1.75)


def test_product_of_gaussians_mask_and_empty_context():
    mu = torch.randn(2, 5, 3)
    var = torch.rand(2, 5, 3) + 0.1
    mask = torch.tensor([[1, 1, 0, 0, 0], [0, 0, 0, 0, 0]], dtype=torch.bool)
    mean, post_var = product_of_gaussians(mu, var, mask)
    ref_mean, ref_var = product_of_gaussians(mu[0, :2], var[0, :2])
    torch.testing.assert_close(mean[0], ref_mean)
    torch.testing.assert_close(post_var[0], ref_var)
    torch.testing.assert_close(mean[1], torch.zeros(3))  # no factors: the prior
    torch.testing.assert_close(post_var[1], torch.ones(3))


def test_variance_floor_of_factors():
    mu = torch.zeros(1, 1)
    mean, var = product_of_gaussians(mu, torch.zeros(1, 1))
    assert var.item() == pytest.approx(1e-7)


def test_kl_term_matches_torch_distributions_summed_over_tasks():
    mean = torch.randn(4, 5)
    var = torch.rand(4, 5) + 0.05
    ref = kl_divergence(Normal(mean, var.sqrt()), Normal(0.0, 1.0)).sum()
    assert kl_to_standard_normal(mean, var).item() == pytest.approx(ref.item(), rel=1e-5)


def test_tanh_gaussian_log_prob_against_reference_formula_and_integration():
    torch.manual_seed(0)
    mean = torch.tensor([0.3, -1.5, 2.0], dtype=torch.float64)
    log_std = torch.tensor([-0.5, 0.2, -1.0], dtype=torch.float64)
    u = mean + log_std.exp() * torch.randn(3, dtype=torch.float64)
    ref = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform()])
    expected = ref.log_prob(torch.tanh(u)).sum()
    got = tanh_gaussian_log_prob(u.unsqueeze(0), mean.unsqueeze(0), log_std.unsqueeze(0))
    assert got.item() == pytest.approx(expected.item(), rel=1e-9)
    # a 1-D density integrates to 1 over (-1, 1): trapezoid on a fine grid in u-space
    m, s = torch.tensor([[0.7]], dtype=torch.float64), torch.tensor([[-0.3]], dtype=torch.float64)
    grid = torch.linspace(-12, 12, 200001, dtype=torch.float64).unsqueeze(-1)
    a = torch.tanh(grid.squeeze(-1))
    dens = tanh_gaussian_log_prob(grid, m.expand_as(grid), s.expand_as(grid)).exp()
    total = torch.trapezoid(dens, a).item()
    assert total == pytest.approx(1.0, abs=1e-6)


def test_tanh_log_prob_is_finite_at_saturation():
    u = torch.tensor([[30.0, -30.0]])
    lp = tanh_gaussian_log_prob(u, torch.zeros(1, 2), torch.zeros(1, 2))
    assert torch.isfinite(lp).all()


def test_twin_q_equals_two_separate_mlps():
    torch.manual_seed(1)
    twin = TwinQ(7, (16, 12, 8))
    x = torch.randn(33, 7)
    out = twin(x)
    for k in range(2):
        ref = MLP(7, (16, 12, 8), 1)
        with torch.no_grad():
            ref.hidden[0].weight.copy_(twin.w0[:, k * 16 : (k + 1) * 16].T)
            ref.hidden[0].bias.copy_(twin.b0[k * 16 : (k + 1) * 16])
            for layer, w, b in zip(ref.hidden[1:], twin.ws, twin.bs, strict=True):
                layer.weight.copy_(w[k].T)
                layer.bias.copy_(b[k, 0])
            ref.last.weight.copy_(twin.w_out[k].T)
            ref.last.bias.copy_(twin.b_out[k, 0])
        torch.testing.assert_close(out[k], ref(x).squeeze(-1), rtol=1e-5, atol=1e-6)


def test_rlkit_initialisation():
    net = MLP(10, (50, 50), 3, init_w=3e-3)
    assert net.hidden[0].weight.abs().max() <= 1 / math.sqrt(10)
    assert torch.all(net.hidden[1].bias == 0.1)
    assert net.last.weight.abs().max() <= 3e-3


def small_agent(use_next_obs: bool = False) -> PearlAgent:
    torch.manual_seed(2)
    return PearlAgent(
        obs_dim=3,
        action_dim=2,
        latent_dim=4,
        net_size=16,
        net_depth=2,
        encoder_hidden=(8,),
        use_next_obs_in_context=use_next_obs,
    )


def hand_check_learner(agent: PearlAgent, **changes) -> PearlLearner:
    """Zero learning rates for the critic and encoder: the policy and V losses, computed
    after the critic step, then see the same networks as a hand computation."""
    kw = dict(
        policy_lr=1e-3,
        qf_lr=0.0,
        vf_lr=1e-3,
        context_lr=0.0,
        discount=0.9,
        reward_scale=5.0,
        kl_lambda=0.1,
        soft_target_tau=0.5,
        policy_mean_reg_weight=1e-3,
        policy_std_reg_weight=1e-3,
    )
    return PearlLearner(agent, **{**kw, **changes})


def test_sac_losses_on_a_tiny_batch_match_hand_computation():
    agent = small_agent()
    # zero learning rates for the critic and encoder: the policy and V losses, computed
    # after the critic step, then see the same networks as the hand computation
    learner = hand_check_learner(agent)
    torch.manual_seed(3)
    T, b = 2, 5
    obs, next_obs = torch.randn(T, b, 3), torch.randn(T, b, 3)
    action = torch.rand(T, b, 2) * 2 - 1
    reward = torch.randn(T, b)
    terminal = torch.zeros(T, b, dtype=torch.bool)
    terminal[0, 1] = True
    context = torch.randn(T, 6, agent.context_dim)
    gen = torch.Generator().manual_seed(11)
    ref_gen = torch.Generator().manual_seed(11)
    target_before = [p.clone() for p in agent.target_vf.parameters()]
    vf_before = [p.clone() for p in agent.vf.parameters()]

    with torch.no_grad():
        mean, var = agent.encoder.posterior(context)
        z = mean + var.sqrt() * torch.randn(mean.shape, generator=ref_gen)
        zf = z.unsqueeze(1).expand(T, b, 4).reshape(T * b, 4)
        o, a, o2 = obs.reshape(T * b, 3), action.reshape(T * b, 2), next_obs.reshape(T * b, 3)
        r, d = reward.reshape(-1), terminal.reshape(-1).float()
        v_next = agent.target_vf(torch.cat([o2, zf], -1)).squeeze(-1)
        q_target = 5.0 * r + (1 - d) * 0.9 * v_next
        q1, q2 = agent.qf(torch.cat([o, a, zf], -1))
        qf_loss = ((q1 - q_target) ** 2).mean() + ((q2 - q_target) ** 2).mean()
        pi_mean, pi_log_std = agent.policy.distribution(torch.cat([o, zf], -1))
        eps = torch.randn(pi_mean.shape, generator=ref_gen)
        u = pi_mean + pi_log_std.exp() * eps
        log_pi = tanh_gaussian_log_prob(u, pi_mean, pi_log_std)
        q_new = agent.qf(torch.cat([o, torch.tanh(u), zf], -1)).min(0).values
        v = agent.vf(torch.cat([o, zf], -1)).squeeze(-1)
        vf_loss = ((v - (q_new - log_pi)) ** 2).mean()
        policy_loss = (
            (log_pi - q_new).mean() + 1e-3 * (pi_mean**2).mean() + 1e-3 * (pi_log_std**2).mean()
        )
        kl = kl_divergence(Normal(mean, var.sqrt()), Normal(0.0, 1.0)).sum()

    latents = learner.infer_latents(context, gen)
    out = learner.update(obs, action, reward, next_obs, terminal, latents, gen)
    assert out["loss/qf"].item() == pytest.approx(qf_loss.item(), rel=1e-5)
    assert out["loss/vf"].item() == pytest.approx(vf_loss.item(), rel=1e-5)
    assert out["loss/policy"].item() == pytest.approx(policy_loss.item(), rel=1e-5)
    assert out["loss/kl"].item() == pytest.approx(kl.item(), rel=1e-5)
    assert all(out[f"grad/{k}_norm"] >= 0 for k in ("qf", "context", "vf", "policy"))
    # soft target update with tau 0.5 towards the *updated* V
    for t0, v0, t1, v1 in zip(
        target_before, vf_before, agent.target_vf.parameters(), agent.vf.parameters(), strict=True
    ):
        torch.testing.assert_close(t1, 0.5 * t0 + 0.5 * v1)
        assert not torch.equal(v0, v1)


def test_encoder_gets_gradient_only_from_q_and_kl():
    agent = small_agent()
    learner = PearlLearner(
        agent,
        policy_lr=0.0,
        qf_lr=0.0,
        vf_lr=0.0,
        context_lr=1e-2,
        discount=0.9,
        reward_scale=1.0,
        kl_lambda=0.0,
        soft_target_tau=0.0,
        policy_mean_reg_weight=0.0,
        policy_std_reg_weight=0.0,
    )
    T, b = 2, 4
    args = (
        torch.randn(T, b, 3),
        torch.rand(T, b, 2),
        torch.randn(T, b),
        torch.randn(T, b, 3),
        torch.zeros(T, b, dtype=torch.bool),
    )
    context = torch.randn(T, 5, agent.context_dim)
    before = [p.clone() for p in agent.encoder.parameters()]
    gen = torch.Generator().manual_seed(0)
    learner.update(*args, learner.infer_latents(context, gen), gen)
    assert any(
        not torch.equal(p0, p1) for p0, p1 in zip(before, agent.encoder.parameters(), strict=True)
    )
    # the policy and V see z detached: their optimisers hold no encoder parameter
    enc = {id(p) for p in agent.encoder.parameters()}
    for name in ("policy", "vf", "qf"):
        params = [p for g in learner.optimizers[name].param_groups for p in g["params"]]
        assert not enc & {id(p) for p in params}


def test_context_rows_layout():
    agent = small_agent(use_next_obs=True)
    o, a, r, o2 = torch.ones(1, 3), 2 * torch.ones(1, 2), torch.tensor([5.0]), 3 * torch.ones(1, 3)
    row = agent.context_rows(o, a, r, o2)
    assert row.tolist() == [[1, 1, 1, 2, 2, 5, 3, 3, 3]]
    assert agent.context_dim == 9
    assert small_agent().context_dim == 6


def test_deterministic_action_is_tanh_of_mean():
    agent = small_agent()
    obs, z = torch.randn(4, 3), torch.randn(4, 4)
    action, pre, _ = agent.act(obs, z, True, None)
    mean, _ = agent.policy.distribution(torch.cat([obs, z], -1))
    torch.testing.assert_close(action, torch.tanh(mean))
    torch.testing.assert_close(pre, mean)
    sampled, pre_s, logp = agent.act(obs, z, False, torch.Generator().manual_seed(0))
    torch.testing.assert_close(sampled, torch.tanh(pre_s))
    assert np.isfinite(logp.detach().numpy()).all()


def test_gradient_norms_are_the_norms_of_the_gradients_each_optimiser_applies():
    """grad/* metrics are the 2-norms of the gradients each group's Adam step used (left in
    the parameters' .grad), one per group."""
    T, b = 2, 4
    torch.manual_seed(1)
    data = (
        torch.randn(T, b, 3),
        torch.rand(T, b, 2),
        torch.randn(T, b),
        torch.randn(T, b, 3),
        torch.zeros(T, b, dtype=torch.bool),
    )
    context = torch.randn(T, 5, 6)
    agent = small_agent()
    learner = hand_check_learner(agent, qf_lr=1e-3, context_lr=1e-3)
    gen = torch.Generator().manual_seed(2)
    out = learner.update(*data, learner.infer_latents(context, gen), gen)
    groups = {"qf": agent.qf, "context": agent.encoder, "vf": agent.vf, "policy": agent.policy}
    for name, module in groups.items():
        grads = [p.grad.flatten() for p in module.parameters()]
        expected = torch.linalg.vector_norm(torch.cat(grads))
        assert out[f"grad/{name}_norm"].item() == pytest.approx(expected.item(), rel=1e-6)
        assert expected > 0


@pytest.mark.parametrize("losses", ["all", "critic"])
def test_transferred_rows_join_the_losses_transfer_losses_names(losses):
    """Transferred rows always join the Q loss with their own targets; under
    `transfer_losses: all` their states also join the V and policy losses (slot's z)."""
    from drat_cli.api import TransferRows

    agent = small_agent()
    learner = hand_check_learner(agent, transfer_losses=losses)
    torch.manual_seed(4)
    T, b, n = 2, 5, 3
    obs, next_obs = torch.randn(T, b, 3), torch.randn(T, b, 3)
    action = torch.rand(T, b, 2) * 2 - 1
    reward = torch.randn(T, b)
    terminal = torch.zeros(T, b, dtype=torch.bool)
    context = torch.randn(T, 6, agent.context_dim)
    rows = TransferRows(
        obs=torch.randn(n, 3),
        action=torch.rand(n, 2) * 2 - 1,
        slot=torch.tensor([1, 0, 1]),
        target=torch.randn(n),
    )
    gen, ref_gen = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    with torch.no_grad():
        mean, var = agent.encoder.posterior(context)
        z = mean + var.sqrt() * torch.randn(mean.shape, generator=ref_gen)
        zf = z.unsqueeze(1).expand(T, b, 4).reshape(T * b, 4)
        o, a, o2 = obs.reshape(T * b, 3), action.reshape(T * b, 2), next_obs.reshape(T * b, 3)
        q_target = 5.0 * reward.reshape(-1) + 0.9 * agent.target_vf(
            torch.cat([o2, zf], -1)
        ).squeeze(-1)
        q_in = torch.cat(
            [torch.cat([o, a, zf], -1), torch.cat([rows.obs, rows.action, z[rows.slot]], -1)]
        )
        y = torch.cat([q_target, rows.target])
        q1, q2 = agent.qf(q_in)
        qf_loss = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
        so, sz = (
            (torch.cat([o, rows.obs]), torch.cat([zf, z[rows.slot]]))
            if losses == "all"
            else (o, zf)
        )
        pi_mean, pi_log_std = agent.policy.distribution(torch.cat([so, sz], -1))
        u = pi_mean + pi_log_std.exp() * torch.randn(pi_mean.shape, generator=ref_gen)
        log_pi = tanh_gaussian_log_prob(u, pi_mean, pi_log_std)
        q_new = agent.qf(torch.cat([so, torch.tanh(u), sz], -1)).min(0).values
        v = agent.vf(torch.cat([so, sz], -1)).squeeze(-1)
        vf_loss = ((v - (q_new - log_pi)) ** 2).mean()
        policy_loss = (
            (log_pi - q_new).mean() + 1e-3 * (pi_mean**2).mean() + 1e-3 * (pi_log_std**2).mean()
        )
    latents = learner.infer_latents(context, gen)
    out = learner.update(obs, action, reward, next_obs, terminal, latents, gen, rows)
    assert out["loss/qf"].item() == pytest.approx(qf_loss.item(), rel=1e-5)
    assert out["loss/vf"].item() == pytest.approx(vf_loss.item(), rel=1e-5)
    assert out["loss/policy"].item() == pytest.approx(policy_loss.item(), rel=1e-5)
    with pytest.raises(ValueError, match="transfer_losses"):
        hand_check_learner(agent, transfer_losses="some")


def test_transferred_row_weights_scale_their_squared_errors_in_the_q_loss():
    """`target.weighting: loss`: each transferred row's squared error times its weight,
    own rows 1, averaged over all rows (the Q loss only)."""
    from drat_cli.api import TransferRows

    agent = small_agent()
    learner = hand_check_learner(agent)
    torch.manual_seed(4)
    T, b, n = 2, 5, 3
    obs, next_obs = torch.randn(T, b, 3), torch.randn(T, b, 3)
    action = torch.rand(T, b, 2) * 2 - 1
    reward = torch.randn(T, b)
    terminal = torch.zeros(T, b, dtype=torch.bool)
    context = torch.randn(T, 6, agent.context_dim)
    weight = torch.tensor([0.0, 2.5, 0.5])
    rows = TransferRows(
        obs=torch.randn(n, 3),
        action=torch.rand(n, 2) * 2 - 1,
        slot=torch.tensor([1, 0, 1]),
        target=torch.randn(n),
        weight=weight,
    )
    gen, ref_gen = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    with torch.no_grad():
        mean, var = agent.encoder.posterior(context)
        z = mean + var.sqrt() * torch.randn(mean.shape, generator=ref_gen)
        zf = z.unsqueeze(1).expand(T, b, 4).reshape(T * b, 4)
        o, a, o2 = obs.reshape(T * b, 3), action.reshape(T * b, 2), next_obs.reshape(T * b, 3)
        q_target = 5.0 * reward.reshape(-1) + 0.9 * agent.target_vf(
            torch.cat([o2, zf], -1)
        ).squeeze(-1)
        q_in = torch.cat(
            [torch.cat([o, a, zf], -1), torch.cat([rows.obs, rows.action, z[rows.slot]], -1)]
        )
        y = torch.cat([q_target, rows.target])
        w = torch.cat([torch.ones(T * b), weight])
        q1, q2 = agent.qf(q_in)
        qf_loss = (w * (q1 - y) ** 2).sum() / len(y) + (w * (q2 - y) ** 2).sum() / len(y)
    latents = learner.infer_latents(context, gen)
    out = learner.update(obs, action, reward, next_obs, terminal, latents, gen, rows)
    assert out["loss/qf"].item() == pytest.approx(qf_loss.item(), rel=1e-5)
