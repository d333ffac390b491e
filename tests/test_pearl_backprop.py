"""The hand-written backward passes of PEARL's update (bases/pearl/backprop.py) against
autograd (tests/pearl_autograd_reference.py): the same losses, the same gradients and the
same parameters after the step, at the `cpu` and `paper` presets' sizes, with and without
transferred rows."""

from __future__ import annotations

import copy

import pytest
import torch

from drat_cli.api import TransferRows
from drat_cli.bases.pearl.agent import PearlAgent
from drat_cli.bases.pearl.learner import PearlLearner
from tests.pearl_autograd_reference import AutogradPearlLearner

# (net_size, encoder_hidden, meta_batch, batch_size, context rows) as the presets set them
SIZES = {
    "cpu": (64, (64, 64, 64), 8, 128, 256),
    "paper": (300, (200, 200, 200), 16, 256, 100),
}
SETTINGS = dict(
    policy_lr=3e-4,
    qf_lr=3e-4,
    vf_lr=3e-4,
    context_lr=3e-4,
    discount=0.96,
    reward_scale=5.0,
    kl_lambda=0.1,
    soft_target_tau=0.005,
    policy_mean_reg_weight=1e-3,
    policy_std_reg_weight=1e-3,
)
OBS, ACT, LATENT = 4, 2, 5


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """‖a − b‖ / ‖b‖ (0 where both are 0)."""
    den = float(torch.linalg.vector_norm(b.double()))
    num = float(torch.linalg.vector_norm((a - b).double()))
    return num / den if den > 0 else num


def batch(preset: str, transfer: str, dtype: torch.dtype):
    net, enc, s, b, ctx_rows = SIZES[preset]
    g = torch.Generator().manual_seed(7)

    def randn(*shape):
        return torch.randn(*shape, generator=g, dtype=dtype)

    data = (
        randn(s, b, OBS),
        torch.rand(s, b, ACT, generator=g, dtype=dtype) * 2 - 1,
        randn(s, b),
        randn(s, b, OBS),
        torch.rand(s, b, generator=g) < 0.05,
    )
    context = randn(s, ctx_rows, OBS + ACT + 1)
    rows = None
    if transfer != "none":
        k = 32 * s
        rows = TransferRows(
            obs=randn(k, OBS),
            action=torch.rand(k, ACT, generator=g, dtype=dtype) * 2 - 1,
            slot=torch.randint(0, s, (k,), generator=g),
            target=randn(k) * 3,
            weight=torch.rand(k, generator=g, dtype=dtype) * 3 if transfer == "weighted" else None,
        )
    return net, enc, data, context, rows


def pair(net: int, enc: tuple[int, ...], dtype: torch.dtype, **changes):
    torch.manual_seed(3)
    agent = PearlAgent(OBS, ACT, LATENT, net, 3, enc, use_next_obs_in_context=False).to(dtype)
    # a critic that is not at its initialisation, so that no gradient is nearly zero
    with torch.no_grad():
        for p in agent.qf.parameters():
            p.add_(torch.randn_like(p) * 0.05)
        agent.target_vf.load_state_dict(agent.vf.state_dict())
    twin = copy.deepcopy(agent)
    settings = {**SETTINGS, **changes}
    return (PearlLearner(agent, **settings), agent), (AutogradPearlLearner(twin, **settings), twin)


def run(learner, agent, data, context, rows, steps: int = 2):
    """`steps` updates on the same batch (the second runs the fused Adam kernel directly,
    the first through `Optimizer.step`)."""
    gen = torch.Generator().manual_seed(11)
    for _ in range(steps):
        out = learner.update(*data, learner.infer_latents(context, gen), gen, rows)
    grads = {n: p.grad.detach().clone() for n, p in agent.named_parameters() if p.grad is not None}
    params = {n: p.detach().clone() for n, p in agent.named_parameters()}
    return out, grads, params


@pytest.mark.parametrize(
    ("preset", "transfer", "losses"),
    [
        ("cpu", "none", "all"),
        ("cpu", "rows", "all"),
        ("cpu", "weighted", "critic"),
        ("paper", "rows", "all"),
    ],
)
def test_the_written_out_update_equals_autograd(preset, transfer, losses):
    """float64, so that the comparison measures the formulas and not float32's summation
    order: every metric, every gradient and every parameter after the step agree to 1e-6
    relative (in fact to about 1e-12)."""
    net, enc, data, context, rows = batch(preset, transfer, torch.float64)
    (fused, a), (ref, b) = pair(net, enc, torch.float64, transfer_losses=losses)
    out_f, grads_f, params_f = run(fused, a, data, context, rows)
    out_r, grads_r, params_r = run(ref, b, data, context, rows)
    assert out_f.keys() == out_r.keys()
    for key in out_r:
        assert rel(out_f[key], out_r[key]) < 1e-6, key
    # every parameter that autograd gives a gradient gets the same one (the target V none)
    assert grads_f.keys() == grads_r.keys()
    assert not any(name.startswith("target_vf") for name in grads_r)
    for name in grads_r:
        assert rel(grads_f[name], grads_r[name]) < 1e-6, name
        assert float(grads_r[name].abs().max()) > 0, name
    for name in params_r:
        assert rel(params_f[name], params_r[name]) < 1e-6, name


def test_float32_gradients_agree_to_round_off():
    """In float32 (what training runs in) the two differ only by summation order."""
    net, enc, data, context, rows = batch("cpu", "rows", torch.float32)
    (fused, a), (ref, b) = pair(net, enc, torch.float32)
    _, grads_f, _ = run(fused, a, data, context, rows)
    _, grads_r, _ = run(ref, b, data, context, rows)
    worst = max(rel(grads_f[n], grads_r[n]) for n in grads_r)
    assert worst < 1e-5, worst


def test_a_learner_restored_from_its_state_steps_as_the_uninterrupted_one():
    """Adam's state cached for the direct kernel call is re-read after `load_state_dict`."""
    net, enc, data, context, rows = batch("cpu", "rows", torch.float32)
    (learner, agent), _ = pair(net, enc, torch.float32)
    (resumed, agent_b), _ = pair(net, enc, torch.float32)
    gen = torch.Generator().manual_seed(5)
    for _ in range(2):
        learner.update(*data, learner.infer_latents(context, gen), gen, rows)
    agent_b.load_state_dict(copy.deepcopy(agent.state_dict()))
    resumed.load_state_dict(copy.deepcopy(learner.state_dict()))
    gen_b = torch.Generator()
    gen_b.set_state(gen.get_state())
    for _ in range(2):
        learner.update(*data, learner.infer_latents(context, gen), gen, rows)
        resumed.update(*data, resumed.infer_latents(context, gen_b), gen_b, rows)
    for (name, p), q in zip(agent.named_parameters(), agent_b.parameters(), strict=True):
        assert torch.equal(p, q), name


def test_update_refuses_latents_it_did_not_infer():
    net, enc, data, context, rows = batch("cpu", "none", torch.float32)
    (fused, _), (ref, _) = pair(net, enc, torch.float32)
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="infer_latents"):
        fused.update(*data, ref.infer_latents(context, gen), gen)
