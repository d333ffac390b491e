"""The maml base end to end (docs/design.md, "The MAML base"): transfer into the inner step,
refusals, methods choosing their base, determinism and resume after a kill."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import progress_numbers

from drat_cli.api import TransferBatch, TransferMode
from drat_cli.bases.maml import baseline as bl
from drat_cli.bases.maml.critic_view import MamlCritic
from drat_cli.compose import compose
from drat_cli.methods import resolve_run_plugins
from drat_cli.targets.drae import DRAETarget
from drat_cli.transfer import SampleTransfer, TransferSettings

SMOKE = ("--env", "point-robot", "--preset", "smoke", "--quiet")


# -- DR advantages of transferred rows ----------------------------------------------------
class CopyRelabeler:
    """Hands over a fixed TransferBatch (a task's own episode, sent to that task)."""

    name, mode = "copy", TransferMode.TRANSFER

    def __init__(self, batch):
        self.batch = batch

    def check_family(self, family):
        pass

    def select(self, family, store, train_ids, rng, critic):
        return self.batch

    def transform_batch(self, *args):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


class Family:
    obs_dim, action_dim, max_path_length = 2, 1, 6
    train_ids = np.arange(2)
    tasks = np.zeros(2)


def own_episode(T: int, gen: torch.Generator) -> TransferBatch:
    obs = torch.randn(1, T + 1, 2, generator=gen).numpy()
    f32 = np.float32
    return TransferBatch(
        obs=obs[:, :T].astype(f32),
        action=np.zeros((1, T, 1), f32),
        pre_tanh_action=np.zeros((1, T, 1), f32),
        next_obs=obs[:, 1:].astype(f32),
        state=obs[:, :T],
        next_state=obs[:, 1:],
        reward=torch.randn(1, T, generator=gen).numpy().astype(f32),
        dense_reward=np.zeros((1, T), f32),
        terminal=np.zeros((1, T), bool),
        behaviour_logp=torch.randn(1, T, generator=gen).numpy().astype(f32),
        valid=np.ones((1, T), bool),
        source_task=np.array([1]),
        target_task=np.array([1]),
    )


@pytest.mark.parametrize("q_hat", ["value", "td"])
def test_dr_advantages_with_unit_weights_and_identical_rewards(q_hat):
    """w_d = 1 (kernel one), ρπ = 1 and the task's own rewards: with Q̂ = V̂ (`value`) DR's
    advantage is GAE(λ = 1) = G_t − V̂(s_t); with Q̂ = r + γV̂(s') (`td`) the one-step TD
    residual r + γV̂(s') − V̂(s), i.e. GAE(λ = 0)."""
    T, gamma = Family.max_path_length, 0.9
    gen = torch.Generator().manual_seed(0)
    batch = own_episode(T, gen)
    target = DRAETarget(DRAETarget.Config(kernel="one", horizon=T))
    transfer = SampleTransfer(
        CopyRelabeler(batch),
        target,
        Family(),
        TransferSettings(batch_size=T),
        generator=gen,
    )
    critic = MamlCritic(2, bl.n_features(2), T, gamma, q_hat)
    coef = torch.randn(2, bl.n_features(2), generator=gen, dtype=torch.float64).numpy()
    critic.set_baselines(np.arange(2), coef)
    transfer.prepare(None, critic, np.random.default_rng(0), gen)  # type: ignore[arg-type]
    rows = transfer.critic_rows(
        np.array([1]), critic.infer_z(np.array([1])), critic, np.random.default_rng(0)
    )
    assert rows is not None and len(rows) == T
    adv = (rows.target - rows.value).double()
    obs = torch.from_numpy(batch.obs[0]).double()
    b = (bl.features(obs, torch.arange(T), T) * torch.from_numpy(coef[1])).sum(-1)
    b_next = (
        bl.features(torch.from_numpy(batch.next_obs[0]).double(), torch.arange(1, T + 1), T)
        * torch.from_numpy(coef[1])
    ).sum(-1)
    r = torch.from_numpy(batch.reward[0]).double()
    if q_hat == "value":
        # the window bootstraps with V̂(s_T) after the last step (a time limit, not terminal)
        g = torch.zeros(T, dtype=torch.float64)
        acc = b_next[-1]
        for t in range(T - 1, -1, -1):
            acc = r[t] + gamma * acc
            g[t] = acc
        expected = g - b
    else:
        expected = r + gamma * b_next - b
    assert torch.allclose(adv, expected, atol=1e-4), (adv, expected)
    assert torch.equal(rows.behaviour_logp, torch.from_numpy(batch.behaviour_logp[0]))


def test_transferred_advantages_share_the_task_normalisation_with_its_own():
    """A sparse task whose own episodes saw no reward has own advantages that are all 0: its
    own std (0) must not scale the transferred rows (it made every advantage NaN on
    point-robot-goal-params-sparse, seeds 3 and 5); own and transferred rows of a task are
    normalised together, the padding stays 0."""
    from drat_cli.api import TransferRows
    from drat_cli.bases.maml.losses import Samples
    from drat_cli.components import build

    cfg = compose("point-robot", "maml", "air", "drae", preset="smoke", overrides=[])
    base = build(cfg).base
    k, n, d, a = 2, 3, base.spec.obs_dim, base.spec.action_dim
    own = Samples(
        obs=torch.zeros(k, n, d),
        action=torch.zeros(k, n, a),
        logp=torch.zeros(k, n),
        adv=torch.zeros(k, n),
        weight=torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0]]),
    )
    adv = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]], dtype=torch.float64)
    valid = own.weight.bool()
    rows = TransferRows(  # two rows for task 0 (advantages 2 and 4), one for task 1 (6)
        obs=torch.ones(3, d),
        action=torch.zeros(3, a),
        slot=torch.tensor([0, 1, 0]),
        target=torch.tensor([2.5, 6.0, 4.5]),
        pre_tanh_action=torch.zeros(3, a),
        behaviour_logp=torch.full((3,), -1.0),
        value=torch.tensor([0.5, 0.0, 0.5]),
    )
    out = base.with_transferred(own, adv, valid, rows)

    def z(x):
        x = np.asarray(x, dtype=np.float64)
        return (x - x.mean()) / (x.std() + 1e-8)

    task0 = z([0.0, 0.0, 2.0, 4.0])  # own (valid), own (valid), moved, moved
    task1 = z([1.0, 2.0, 3.0, 6.0])
    want = np.array(
        [[task0[0], task0[1], 0.0, task0[2], task0[3]], [*task1, 0.0]], dtype=np.float32
    )
    np.testing.assert_allclose(out.adv.numpy(), want, rtol=1e-6, atol=1e-7)
    coef = float(base.c.transfer_coef)
    assert out.weight.tolist() == [[1.0, 1.0, 0.0, coef, coef], [1.0, 1.0, 1.0, coef, 0.0]]
    assert out.logp[:, 3:].tolist() == [[-1.0, -1.0], [-1.0, 0.0]]
    assert bool(torch.isfinite(out.adv).all())
    # `target.weighting: loss`: the rows' weights multiply transfer_coef, in slot order
    weighted = base.with_transferred(
        own, adv, valid, replace(rows, weight=torch.tensor([0.5, 2.0, 1.5]))
    )
    assert weighted.weight.tolist() == [
        [1.0, 1.0, 0.0, 0.5 * coef, 1.5 * coef],
        [1.0, 1.0, 1.0, 2.0 * coef, 0.0],
    ]
    torch.testing.assert_close(weighted.adv, out.adv)


# -- the CLI ------------------------------------------------------------------------------
def test_relabel_none_is_bit_identical_to_plain_maml(cli, tmp_path):
    cli("train", *SMOKE, "--method", "maml", "--run-dir", tmp_path / "plain")
    cli(
        "train",
        *SMOKE,
        "--base",
        "maml",
        "--relabel",
        "none",
        "--target",
        "drae",
        "--run-dir",
        tmp_path / "none",
    )
    assert progress_numbers(tmp_path / "plain") == progress_numbers(tmp_path / "none")


@pytest.mark.parametrize("relabel", ["hfr", "htr"])
def test_relabelers_that_need_a_q_critic_or_hindsight_are_refused(cli, tmp_path, relabel):
    out = cli(
        "train",
        *SMOKE,
        "--base",
        "maml",
        "--relabel",
        relabel,
        "--target",
        "td",
        "--run-dir",
        tmp_path / "r",
        expect=2,
    ).output
    flat = " ".join(out.split())
    assert "cannot run on the maml base" in flat and "none, return, air" in flat
    assert not (tmp_path / "r").exists()


class ThirdPartyRelabeler(CopyRelabeler):
    """A plugin's TRANSFER relabeler, not one of the built-ins the maml base names."""

    name = "third-party"


class ScoresWithQ(ThirdPartyRelabeler):
    needs_q_critic = True  # like HFR: select scores trajectories with a Q critic


def test_maml_refuses_relabelers_by_what_they_need_not_by_name():
    """A relabeler declaring `needs_q_critic` is refused with the same error HFR gets; one
    that declares nothing (the protocol's default, False) is built on."""
    from drat_cli import discovery
    from drat_cli.bases.maml.base import Maml
    from drat_cli.relabel.hfr import HFRRelabel, HFRRelabelConfig
    from drat_cli.targets.td import TDTarget

    cfg = compose("point-robot", "maml", "none", "td", preset="smoke")
    family = discovery.load("envs", "point-robot")(cfg.env)
    backend = discovery.load("backends", family.backends[0])()
    refusals = []
    hfr = HFRRelabel(HFRRelabelConfig(move=False))  # TRANSFER mode: refused for its need
    for relabeler in (ScoresWithQ(None), hfr):
        with pytest.raises(ValueError) as err:
            Maml(cfg, family, backend, relabeler, TDTarget())
        refusals.append(" ".join(str(err.value).split()).replace(relabeler.name, "NAME"))
    assert refusals[0] == refusals[1]
    assert "cannot run on the maml base" in refusals[0] and "none, return, air" in refusals[0]
    base = Maml(cfg, family, backend, ThirdPartyRelabeler(None), TDTarget())
    assert base.transferring


def test_methods_choose_their_base():
    assert resolve_run_plugins("point-robot", None, None, None, "maml") == (
        "maml",
        "none",
        "td",
        "maml",
    )
    assert resolve_run_plugins("hopper-params", None, None, None, "maml-drat")[:3] == (
        "maml",
        "return",
        "drae",
    )
    assert resolve_run_plugins("point-robot", None, None, None, "maml-drat")[:3] == (
        "maml",
        "air",
        "drae",
    )
    assert resolve_run_plugins("point-robot", None, None, None, "drat")[0] == "pearl"
    # --base wins over the method's; the label then names what runs
    assert resolve_run_plugins("point-robot", "pearl", None, None, "maml") == (
        "pearl",
        "none",
        "td",
        "pearl",
    )
    assert resolve_run_plugins("point-robot", "maml", "none", "td", None)[3] == "maml"
    cfg = compose("point-robot", "maml", "none", "td", preset="smoke")
    assert cfg.base.name == "maml" and cfg.base.meta_batch == 3  # the preset's bases.maml
    assert compose("point-robot", "pearl", "none", "td", preset="smoke").base.meta_batch == 4


def test_sweep_runs_maml_methods_on_their_base(tmp_path, monkeypatch):
    from drat_cli import sweep

    monkeypatch.setattr(sweep, "_run_locked", lambda *a: 0)  # no processes: the checks only
    import drat_cli.compose as composition

    calls = []
    orig = composition.compose
    monkeypatch.setattr(
        composition,
        "compose",
        lambda env, base, *a, **k: calls.append(base) or orig(env, base, *a, **k),
    )
    from rich.console import Console

    sweep.run_sweep(
        tmp_path / "s", ["point-robot"], ["maml", "pearl"], 1, "smoke", 1, [], Console()
    )
    assert calls == ["maml", "pearl"]  # its runs' commands name the method: train picks the base


def test_trpo_and_first_order_and_two_inner_steps_run(cli, tmp_path):
    for i, extra in enumerate(
        [("base.outer=trpo",), ("base.first_order=true",), ("base.inner_steps=2",)]
    ):
        run = tmp_path / f"r{i}"
        cli("train", *SMOKE, "--method", "maml", "--run-dir", run, *extra)
        rows = progress_numbers(run)
        assert len(rows) == 2 and all(np.isfinite(float(r["eval/return_test"])) for r in rows)
        assert "eval/return_test_pre" in rows[-1]
        if extra == ("base.inner_steps=2",):
            assert rows[-1]["eval/return_test_step2"] == rows[-1]["eval/return_test"]


def test_bad_maml_values_are_clear_errors(cli, tmp_path):
    out = cli(
        "train", *SMOKE, "--method", "maml", "--run-dir", tmp_path / "r", "base.outer=sgd", expect=2
    ).output
    assert "base.outer" in out and "ppo" in out
    out = cli(
        "train",
        *SMOKE,
        "--method",
        "maml",
        "--run-dir",
        tmp_path / "r",
        "base.num_train_steps_per_itr=3",
        expect=2,
    ).output
    assert "unknown config key" in out


@pytest.mark.parametrize("method", ["maml", "maml-drat"])
def test_maml_resume_after_kill_gives_identical_numbers(cli, crash, tmp_path, method):
    args = (
        "--env",
        "point-robot-params",
        "--method",
        method,
        "--preset",
        "smoke",
        "--quiet",
        "env.n_train_tasks=4",
        "env.n_test_tasks=2",
    )
    cli("train", *args, "--run-dir", tmp_path / "straight", "run.iterations=3")
    cli("train", *args, "--run-dir", tmp_path / "again", "run.iterations=3")
    straight = progress_numbers(tmp_path / "straight")
    assert progress_numbers(tmp_path / "again") == straight  # same seed, same numbers
    killed = tmp_path / "killed"
    crash("after-checkpoint", 1, "train", *args, "--run-dir", killed, "run.iterations=3")
    assert len(progress_numbers(killed)) == 2
    cli("train", "--resume", killed, "--quiet")
    assert progress_numbers(killed) == straight
    if method == "maml-drat":
        assert float(straight[-1]["transfer/trajectories"]) > 0
        assert float(straight[-1]["target/rho_pi_mean"]) == 1.0
    payload = torch.load(killed / "checkpoints" / "latest.pt", weights_only=True)
    assert payload["base"]["policy"].dim() == 1


@pytest.mark.slow
def test_maml_learns_on_point_robot(cli, tmp_path):
    """After a `quick` run on point-robot the post-update test return beats the pre-update
    one and iteration 0's by margins calibrated once over seeds 0–2 (2026-12-14): post − pre
    at the end was 6.02, 5.50, 5.00 (mean − 2 std = 4.49), post at the end − post at
    iteration 0 was 7.02, 8.47, 8.73 (mean − 2 std = 6.23); the margins are those, rounded
    down. This test runs seed 0."""
    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        "point-robot",
        "--method",
        "maml",
        "--preset",
        "quick",
        "--quiet",
        "--run-dir",
        run,
        "run.eval_every=1",
        "run.threads=1",
    )
    rows = progress_numbers(run)
    first, last = rows[0], rows[-1]
    assert float(last["eval/return_test"]) - float(last["eval/return_test_pre"]) > 4.4
    assert float(last["eval/return_test"]) - float(first["eval/return_test"]) > 6.2
