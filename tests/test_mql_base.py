"""The mql base (docs/design.md, "The MQL base"): history windows, the TD3 target, the
propensity weights β, the adaptation leaving the meta-trained state alone, refusals,
presets, determinism and resume after a kill."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch
from conftest import progress_numbers

from drat_cli.bases.mql import history as hist
from drat_cli.bases.mql.networks import Actor, HistoryContext
from drat_cli.bases.mql.propensity import BETA_FLOOR, fit_classifier, propensity
from drat_cli.bases.mql.sampler import rollout
from drat_cli.bases.mql.td3 import td3_target
from drat_cli.buffers import TaskBuffers
from drat_cli.components import build
from drat_cli.compose import compose
from drat_cli.methods import resolve_run_plugins

SMOKE = ("--env", "point-robot", "--preset", "smoke", "--quiet")


# -- history windows ----------------------------------------------------------------------
def path(length: int, base: float) -> dict[str, np.ndarray]:
    """A trajectory whose every field names its step: obs (base + t, −t), action base + 100 + t,
    reward base + 1000 + t."""
    t = np.arange(length, dtype=np.float32)
    return {
        "obs": np.stack([base + t, -t], -1),
        "action": (base + 100 + t)[:, None],
        "reward": base + 1000 + t,
        "next_obs": np.stack([base + t + 1, -t - 1], -1),
        "terminal": np.zeros(length, bool),
        "step": np.arange(length, dtype=np.int32),
    }


def entry_of(p: dict[str, np.ndarray], t: int) -> list[float]:
    return [float(p["action"][t, 0]), float(p["reward"][t]), *map(float, p["obs"][t])]


def expected_window(p: dict[str, np.ndarray], t: int, H: int) -> np.ndarray:
    """Steps t − H … t − 1 of the trajectory, oldest first, zeros before its start."""
    return np.array([entry_of(p, k) if k >= 0 else [0.0] * 4 for k in range(t - H, t)])


def test_windows_hold_exactly_the_previous_history_length_steps():
    H = 3
    store = TaskBuffers(2, hist.store_fields(2, 1), 100)
    first, second = path(6, 0.0), path(4, 50.0)
    store.add_path(1, first)
    store.add_path(1, second)  # right after the first: windows must not reach into it
    batch = hist.draw_all(store, 1, H)
    assert len(batch) == 10
    for i, (p, t) in enumerate([(first, t) for t in range(6)] + [(second, t) for t in range(4)]):
        np.testing.assert_array_equal(batch.history[i].numpy(), expected_window(p, t, H))
        # the target window is the one shifted by one step: the context at s_{t+1}
        np.testing.assert_array_equal(batch.next_history[i].numpy(), expected_window(p, t + 1, H))
        np.testing.assert_array_equal(batch.obs[i].numpy(), p["obs"][t])
        np.testing.assert_array_equal(batch.next_obs[i].numpy(), p["next_obs"][t])
    # t = 4 of the first trajectory: steps 1, 2, 3 and nothing else
    np.testing.assert_array_equal(
        batch.history[4].numpy(), np.array([entry_of(first, k) for k in (1, 2, 3)])
    )
    np.testing.assert_array_equal(
        batch.next_history[4].numpy(), np.array([entry_of(first, k) for k in (2, 3, 4)])
    )
    # the second trajectory's first step sees nothing of the first
    assert not batch.history[6].any()


def test_the_gru_context_depends_on_the_window_only():
    H = 3
    torch.manual_seed(0)
    ctx = HistoryContext(4, 5)
    a, b = path(6, 0.0), path(6, 0.0)
    b["reward"][0] = -77.0  # step 0 lies outside step 4's window (steps 1 … 3)
    c = path(6, 0.0)
    c["reward"][3] = -77.0  # inside it
    out = []
    for p in (a, b, c):
        store = TaskBuffers(1, hist.store_fields(2, 1), 100)
        store.add_path(0, p)
        window = hist.draw_all(store, 0, H).history[4:5]
        with torch.no_grad():
            out.append(ctx(window))
            # the GRU's final state over the hand-built window, from a zero state
            _, h = ctx.gru(torch.tensor(expected_window(p, 4, H))[None].float())
            torch.testing.assert_close(out[-1], h[0], rtol=0, atol=0)
    assert torch.equal(out[0], out[1])
    assert not torch.equal(out[0], out[2])


def test_windows_in_a_wrapped_ring_stop_where_the_stored_data_starts():
    H = 4
    store = TaskBuffers(1, hist.store_fields(2, 1), 8)  # a ring of 8 transitions
    first, second = path(5, 0.0), path(5, 50.0)
    store.add_path(0, first)
    store.add_path(0, second)  # overwrites the first trajectory's steps 0 and 1
    batch = hist.draw_all(store, 0, H)
    assert len(batch) == 8
    np.testing.assert_array_equal(batch.obs[0].numpy(), first["obs"][2])  # oldest kept
    assert not batch.history[0].any()  # steps 0, 1 are gone: never read the ring's newer rows
    np.testing.assert_array_equal(batch.history[1].numpy()[-1], entry_of(first, 2))
    assert not batch.history[1].numpy()[:-1].any()
    for t in range(5):
        np.testing.assert_array_equal(batch.history[3 + t].numpy(), expected_window(second, t, H))


def test_the_acting_context_is_the_stored_window():
    """What the actor saw while collecting is what training reads back out of the store."""
    cfg = compose("point-robot", "mql", "none", "td", preset="smoke")
    comps = build(cfg)
    base = comps.base
    seen: list[torch.Tensor] = []

    class Recording(Actor):
        def forward(self, obs, history):
            seen.append(history.clone())
            return super().forward(obs, history)

    actor = Recording(2, 2, [8], 4)
    roll = rollout(base.env, actor, np.array([0, 1]), 20, base.H, 2, "explore", base.rng, 0.3)
    store = TaskBuffers(len(comps.family.tasks), hist.store_fields(2, 2), 100)
    for k in range(2):
        store.add_path(k, roll.path(k))
    for k in range(2):
        windows = hist.draw_all(store, k, base.H).history
        for t in range(int(roll.length[k])):
            torch.testing.assert_close(windows[t], seen[t][k], rtol=0, atol=0)


# -- TD3's target -------------------------------------------------------------------------
def test_td3_target_with_clipped_noise_and_the_min_of_twin_critics():
    n, H = 6, 2
    gen = torch.Generator().manual_seed(3)
    a_target = torch.tensor(
        [[0.9, -0.2], [0.0, 0.0], [-0.95, 0.5], [0.3, 0.3], [1.0, -1.0], [0.1, 0.7]]
    )
    batch = hist.Batch(
        obs=torch.zeros(n, 1),
        action=torch.zeros(n, 2),
        reward=torch.arange(n, dtype=torch.float32),
        next_obs=torch.arange(n, dtype=torch.float32)[:, None],
        terminal=torch.tensor([False, False, True, False, False, True]),
        history=torch.zeros(n, H, 4),
        next_history=torch.full((n, H, 4), 2.0),
    )

    def actor_target(obs, history):
        assert torch.equal(history, batch.next_history)  # the shifted window
        return a_target

    def critic_target(obs, action, history):
        assert torch.equal(history, batch.next_history)
        return action.sum(-1) + obs[:, 0], 2.0 * action[:, 0] - 0.5

    sigma, c, gamma = 0.8, 0.5, 0.9
    y = td3_target(actor_target, critic_target, batch, gamma, sigma, c, gen)
    # by hand, with the same normal draws
    eps = torch.randn((n, 2), generator=torch.Generator().manual_seed(3)).double().numpy() * sigma
    assert (np.abs(eps) > c).any() and (np.abs(eps) < c).any()  # clipping matters here
    a = np.clip(a_target.double().numpy() + np.clip(eps, -c, c), -1.0, 1.0)
    assert (np.abs(a_target.numpy() + np.clip(eps, -c, c)) > 1).any()  # so does the action bound
    q1 = a.sum(-1) + np.arange(n)
    q2 = 2.0 * a[:, 0] - 0.5
    assert (q1 < q2).any() and (q2 < q1).any()
    done = np.array([0, 0, 1, 0, 0, 1])
    expected = np.arange(n) + gamma * (1 - done) * np.minimum(q1, q2)
    np.testing.assert_allclose(y.double().numpy(), expected, rtol=0, atol=1e-5)


# -- β ------------------------------------------------------------------------------------
@pytest.mark.parametrize("prior_correction", [False, True])
def test_beta_on_two_gaussians_is_the_clamped_zeroed_density_ratio(prior_correction):
    """new ~ N(1, 1), meta ~ N(0, 1): log p_new/p_meta = x − ½; the classes' sizes differ, so
    without the correction β carries their ratio n_new / n_meta (the reference's β)."""
    rng = np.random.default_rng(0)
    n_new, n_meta = 20_000, 50_000
    x_new, x_meta = rng.normal(1.0, 1.0, (n_new, 1)), rng.normal(0.0, 1.0, (n_meta, 1))
    clf = fit_classifier(x_new, x_meta, C=0.06, max_iter=2000)
    clip = 1.1
    grid = np.linspace(-3.5, 3.0, 53)[:, None]
    beta = propensity(clf, grid, clip, prior_correction=prior_correction).double().numpy()
    log_ratio = grid[:, 0] - 0.5 + (0.0 if prior_correction else math.log(n_new / n_meta))
    expected = np.exp(np.minimum(log_ratio, clip))
    expected[expected < BETA_FLOOR] = 0.0
    # sampling error of the fitted logit: a few hundredths in log space over this range
    near_edge = np.isclose(np.exp(log_ratio), BETA_FLOOR, rtol=0.1)
    kept = expected > 0
    assert kept.sum() > 10 and (~kept).sum() > 3 and (expected == math.exp(clip)).sum() > 3
    np.testing.assert_allclose(beta[kept & ~near_edge], expected[kept & ~near_edge], rtol=0.05)
    assert (beta[~kept & ~near_edge] == 0).all()
    assert beta.max() <= math.exp(clip) * (1 + 1e-6)


# -- the base through the CLI -------------------------------------------------------------
def test_method_mql_chooses_the_mql_base_and_the_presets_have_its_keys():
    assert resolve_run_plugins("point-robot", None, None, None, "mql") == (
        "mql",
        "none",
        "td",
        "mql",
    )
    assert resolve_run_plugins("hopper-params", None, None, None, "mql")[:3] == (
        "mql",
        "none",
        "td",
    )
    defaults = compose("hopper-params", "mql", "none", "td")
    assert (defaults.base.history_length, defaults.base.beta_clip) == (10, 1.1)
    assert (defaults.base.lam_csc, defaults.base.lr) == (0.06, 8e-4)
    for preset in ("smoke", "quick", "cpu"):
        for env in ("point-robot", "point-robot-params", "hopper-params"):
            cfg = compose(env, "mql", "none", "td", preset=preset)
            assert cfg.base.name == "mql" and cfg.base.hidden_sizes != [300, 300], (preset, env)
    assert compose("hopper-params", "mql", "none", "td", preset="cpu").base.num_tasks_sample == 25


@pytest.mark.parametrize("relabel", ["air", "return", "hfr", "htr"])
def test_relabelers_are_refused_naming_the_valid_one(cli, tmp_path, relabel):
    out = cli(
        "train",
        *SMOKE,
        "--base",
        "mql",
        "--relabel",
        relabel,
        "--target",
        "td",
        "--run-dir",
        tmp_path / "r",
        expect=2,
    ).output
    flat = " ".join(out.split())
    assert "cannot run on the mql base" in flat and "Valid relabelers for --base mql: none" in flat
    assert not (tmp_path / "r").exists()


def test_without_scikit_learn_the_base_is_a_clear_error_naming_the_extra(
    cli, tmp_path, monkeypatch
):
    for name in [m for m in sys.modules if m == "sklearn" or m.startswith("sklearn.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "sklearn", None)  # `import sklearn…` raises ImportError
    monkeypatch.setitem(sys.modules, "sklearn.linear_model", None)
    out = cli("train", *SMOKE, "--method", "mql", "--run-dir", tmp_path / "r", expect=2).output
    flat = " ".join(out.split())
    assert "scikit-learn is not installed" in flat and "drat-cli[mql]" in flat
    assert "Traceback" not in out and "\n\n" not in out.strip()  # one paragraph
    assert not (tmp_path / "r").exists()


def meta_state(base) -> dict:
    """Every tensor and random state of the meta-trained agent, copied."""

    def clone(x):
        if isinstance(x, torch.Tensor):
            return x.clone()
        if isinstance(x, dict):
            return {k: clone(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return type(x)(clone(v) for v in x)
        return x

    return {
        "base": clone(base.state_dict(buffers=True)),
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": np.random.get_state()[1].copy(),
    }


def assert_same(a, b, where="state"):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), where
    else:
        assert a == b, where


def test_evaluate_leaves_the_meta_trained_state_bit_identical():
    cfg = compose("point-robot", "mql", "none", "td", preset="smoke")
    base = build(cfg).base
    base.initial_collection()
    base.train_iteration(0)
    before = meta_state(base)
    params = {k: v.clone() for k, v in base.nets.actor.state_dict().items()}
    res = base.evaluate("test", None, np.random.default_rng(5))
    assert_same(meta_state(base), before)
    again = base.evaluate("test", None, np.random.default_rng(5))
    assert res == again  # evaluation is a function of its own random stream
    assert_same(meta_state(base), before)
    base.evaluate("train", None, np.random.default_rng(6))
    assert_same(meta_state(base), before)
    # the adaptation did move its copy (so the check above is not vacuous)
    assert res["adaptation"]["prox_actor"] > 0 and res["mean"] != res["returns"]["pre"]
    assert all(torch.equal(params[k], v) for k, v in base.nets.actor.state_dict().items())
    # and training goes on as if nothing had been evaluated
    fresh = build(cfg).base
    fresh.initial_collection()
    fresh.train_iteration(0)
    assert fresh.train_iteration(1) == base.train_iteration(1)


def test_mql_resume_after_kill_gives_identical_numbers(cli, crash, tmp_path):
    args = (
        "--env",
        "point-robot-params",
        "--method",
        "mql",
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
    assert {"eval/return_test_pre", "eval/return_test", "loss/critic"} <= straight[-1].keys()
    killed = tmp_path / "killed"
    crash("after-checkpoint", 1, "train", *args, "--run-dir", killed, "run.iterations=3")
    assert len(progress_numbers(killed)) == 2
    cli("train", "--resume", killed, "--quiet")
    assert progress_numbers(killed) == straight
    payload = torch.load(killed / "checkpoints" / "latest.pt", weights_only=True)
    assert set(payload["base"]) >= {"nets", "replay", "optim", "rng", "gen"}
    # a snapshot (weights only) holds what adaptation reads: `drat eval` adapts from it
    out = cli("eval", killed / "checkpoints" / "iter_000002.pt", "--tasks", "test").output
    assert "return" in out.lower()
