"""What the components create follows the device they are given, checked without a GPU.

Torch's `meta` device holds shapes, not numbers: a tensor put there by a component given
`device=meta`, or made from inputs there, stays there, and one the code made on the CPU
by mistake either shows up as a CPU tensor or fails when it meets a meta one. That is
what a CUDA run would hit, so these checks catch on the CPU the mistakes a GPU would.
Code that reads numbers back (`float`, early stopping, diagnostics) cannot run on meta;
the CUDA tests in tests/test_device.py cover it where a GPU is present.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_transfer import Family, FixedRelabeler, coded_batch, empty_store

import drat_cli.bases.maml.base as maml_base
import drat_cli.bases.mql.base as mql_base
import drat_cli.bases.pearl.base as pearl_base
from drat_cli.api import TransferMode
from drat_cli.bases.maml import baseline as bl
from drat_cli.bases.maml.critic_view import MamlCritic
from drat_cli.bases.maml.losses import Samples, adapt
from drat_cli.bases.maml.policy import PolicySpec, log_prob, sample
from drat_cli.bases.mql.history import Batch
from drat_cli.bases.mql.networks import Nets
from drat_cli.bases.mql.td3 import prox_penalty, td3_target
from drat_cli.components import build
from drat_cli.compose import compose
from drat_cli.targets import estimators as est
from drat_cli.targets import kernels
from drat_cli.targets.importance import ISConfig, ISTarget
from drat_cli.targets.td import TDTarget
from drat_cli.transfer import SampleTransfer, TransferSettings
from drat_cli.transfer.dynamics import DynamicsEnsemble

META = torch.device("meta")
# state the bases keep on the host whatever run.device says: the trajectory store, the CPU
# generators' states and the relabeler's (AIR's pool: episode ids into the store)
HOST = ("replay", "encoder_buffer", "gen", "relabeler")


def m(*shape: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.zeros(shape, dtype=dtype, device=META)


def leaves(tree, path=""):
    """(dotted path, tensor) of every tensor in a nested state, the host's parts left out."""
    if isinstance(tree, torch.Tensor):
        yield path, tree
    elif isinstance(tree, dict):
        for k, v in tree.items():
            if k not in HOST:
                yield from leaves(v, f"{path}.{k}")
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            yield from leaves(v, f"{path}[{i}]")


def optimizers(obj, depth: int = 2):
    """The torch optimisers held by `obj` or by the objects it holds (to `depth`)."""
    for value in vars(obj).values():
        if isinstance(value, torch.optim.Optimizer):
            yield value
        elif depth > 0 and hasattr(value, "__dict__") and not isinstance(value, type):
            yield from optimizers(value, depth - 1)


@pytest.mark.parametrize(
    ("env", "method", "relabel", "target"),
    [
        ("point-robot", "pearl", "air", "drae-mb"),
        ("point-robot", "maml", "air", "drae"),
        ("point-robot", "mql", "none", "td"),
    ],
)
def test_every_base_puts_its_state_where_run_device_says(monkeypatch, env, method, relabel, target):
    asked: list[str] = []

    def on_meta(name: str) -> torch.device:
        asked.append(name)
        return META

    for module in (pearl_base, maml_base, mql_base):
        monkeypatch.setattr(module, "resolve_device", on_meta)
    cfg = compose(env, method, relabel, target, preset="smoke")
    cfg.run.device = "cuda"
    base = build(cfg, check=False).base
    assert asked == ["cuda"]  # the config's value reached the base
    on_cpu = [p for p, t in leaves(base.state_dict(buffers=True)) if t.device != META]
    assert on_cpu == []
    opts = list(optimizers(base))
    assert opts, "no optimiser found"
    for opt in opts:
        assert {p.device for g in opt.param_groups for p in g["params"]} == {META}
    if method != "mql":
        assert base.transfer.device == META
        assert base.transfer.dynamics is not None
        assert {p.device for p in base.transfer.dynamics.parameters()} == {META}


def test_the_dynamics_ensemble_lives_on_its_device():
    ens = DynamicsEnsemble(3, 2, 1, hidden=(8,), device=META)
    assert {t.device for t in [*ens.parameters(), *ens.buffers()]} == {META}
    assert {p.device for g in ens.optimizer.param_groups for p in g["params"]} == {META}
    assert ens.normalised_delta(np.zeros((4, 2)), np.ones((4, 2))).device == META  # arrays moved


def test_the_estimators_follow_their_inputs():
    b, h, d = 3, 4, 2
    r, w, v = m(b, h), m(b, h), m(b, h)
    done = m(b, h, dtype=torch.bool)
    outs = [
        est.off_policy_values(r, w, w, m(b), 0.9, done),
        est.dr_values(r, v, v, w, w, m(b), 0.9, done, clip=10.0),
        est.next_values(v, m(b), done),
        *est.policy_ratio(v, v, 3.0),
        est.log_ratio_to_weight(v, 0.1, 1.0),
        est.drae_weights(r, 0.5, d, 0.1),
        *est.rho_var(w, v, v, v, 0.9),
        kernels.between_task_log_weight(m(b, d), m(b, d), m(b, d), m(b, d)),
        kernels.smoothed_ratio_log_weight(*(m(b, d) for _ in range(6))),
        kernels.model_based_targets(r, w, v, v, v, 0.9, done),
    ]
    assert {o.device for o in outs} == {META}


@pytest.mark.parametrize(
    "target", [TDTarget(), ISTarget(ISConfig(dynamics_weight="none"))], ids=["td", "is-none"]
)
def test_unit_weights_are_made_where_the_transitions_are(target):
    ids = m(5, dtype=torch.long)
    w, _ = target.dynamics_weights(ids, ids, m(5, 4, 2), m(5, 4, 1), m(5, 4, 2), None, 0.0)
    assert w.device == META and w.shape == (5, 4)


class SpyTarget(TDTarget):
    """TD, recording the devices of what the transfer component hands its weights."""

    def __init__(self) -> None:
        super().__init__()
        self.devices: set[torch.device] = set()

    def dynamics_weights(self, *args, valid=None, **kwargs):
        tensors = [a for a in (*args, valid) if isinstance(a, torch.Tensor)]
        self.devices |= {t.device for t in tensors}
        return torch.ones(tuple(args[2].shape[:2])), {}


class Seen(Exception):
    """Raised by the spy critic once it has seen its inputs."""


class SpyCritic:
    """A WindowCritic that records the devices of the windows it is asked to evaluate."""

    discount, reward_scale, reward_field, behaviour_is_policy = 0.9, 1.0, "reward", False

    def __init__(self) -> None:
        self.devices: set[torch.device] = set()

    def window_values(self, obs, action, pre_tanh_action, next_obs, z, needs_critic, window=None):
        assert window is not None
        self.devices |= {t.device for t in (obs, action, pre_tanh_action, next_obs, z)}
        self.devices |= {t.device for t in window.values()}
        raise Seen


def test_the_transfer_component_moves_its_inputs_to_its_device():
    batch = coded_batch([0, 1, 2], [1, 2, 3], lengths=[6, 4, 5])
    target = SpyTarget()
    relabeler = FixedRelabeler(batch)
    assert relabeler.mode is TransferMode.TRANSFER
    settings = TransferSettings(batch_size=4)
    transfer = SampleTransfer(
        relabeler, target, Family(), settings, torch.Generator().manual_seed(0), device=META
    )
    critic, rng = SpyCritic(), np.random.default_rng(0)
    transfer.prepare(empty_store(), critic, rng, torch.Generator())
    assert target.devices == {META}  # w_d is computed on the device
    assert transfer.transfer_set is not None
    assert transfer.transfer_set.w_d.device.type == "cpu"  # the set stays where windows are drawn
    with pytest.raises(Seen):
        transfer.critic_rows(np.array([1, 2, 3]), torch.zeros(3, 5), critic, rng)
    assert critic.devices == {META}  # windows and latents moved before the critic sees them


def test_maml_policy_baseline_and_adaptation_follow_theta():
    spec = PolicySpec(3, 2, (4,))
    theta = spec.init(torch.Generator().manual_seed(0)).to(META)
    obs = m(2, 5, 3)
    action, logp = sample(spec, theta, obs, torch.Generator().manual_seed(0))  # noise moved
    assert action.device == META and logp.device == META
    s = Samples(obs=obs, action=m(2, 5, 2), logp=m(2, 5), adv=m(2, 5), weight=m(2, 5))
    (adapted,) = adapt(spec, theta, [s], 0.1)
    assert adapted.device == META and log_prob(spec, adapted, obs, s.action).device == META
    valid = m(2, 5, dtype=torch.bool)
    feats = bl.features(obs.double(), torch.arange(5, device=META).expand(2, 5), 5)
    ret = bl.discounted_returns(m(2, 5), valid, 0.9)
    adv = bl.gae(m(2, 5), m(2, 5), valid, 0.9, 0.95)
    outs = (feats, ret, adv, *bl.normalise(adv, valid))
    assert {t.device for t in outs} == {META}


def test_maml_critic_computes_on_its_device():
    critic = MamlCritic(4, bl.n_features(3), 5, 0.9, "td", device=META)
    critic.set_baselines(np.array([1, 2]), np.ones((2, bl.n_features(3))))
    z = critic.infer_z(np.array([1, 2]))
    window = {
        "step": m(2, 5, dtype=torch.long),
        "terminal": m(2, 5, dtype=torch.bool),
        "reward": m(2, 5),
    }
    vals = critic.window_values(m(2, 5, 3), m(2, 5, 2), m(2, 5, 2), m(2, 5, 3), z, True, window)
    assert z.device == META and {vals.v.device, vals.q.device, vals.v_next.device} == {META}


def test_mql_td3_target_and_proximal_term_follow_the_networks():
    nets = Nets.build(3, 2, [8], 4).to(META)
    assert nets.device == META
    b = Batch(
        obs=m(6, 3),
        action=m(6, 2),
        reward=m(6),
        next_obs=m(6, 3),
        terminal=m(6, dtype=torch.bool),
        history=m(6, 4, 6),
        next_history=m(6, 4, 6),
    )
    gen = torch.Generator().manual_seed(0)  # the target policy's noise is drawn here, moved
    y = td3_target(nets.actor_target, nets.critic_target, b, 0.99, 0.2, 0.5, gen)
    assert y.device == META and prox_penalty(nets.actor, nets.actor_target).device == META
