"""drat plot's statistics (rliable) against hand computations, and its tables on sweeps."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from drat_cli import stats


def hand_iqm(values: np.ndarray) -> float:
    v = np.sort(np.asarray(values, dtype=float).ravel())
    cut = int(0.25 * len(v))  # scipy's trim_mean cuts floor(0.25 n) from each end
    return float(v[cut : len(v) - cut].mean())


def test_iqm_and_its_ci_equal_a_hand_computed_stratified_bootstrap():
    x = np.array([0.1, 0.5, 0.2, 0.9, 0.4, 0.7, -0.3, 1.4])
    reps = 500
    got = stats.interval_estimates({"m": x}, reps=reps, seed=7)["m"]
    assert got["iqm"] == pytest.approx(hand_iqm(x), abs=1e-12)
    assert got["iqm"] == pytest.approx(np.mean([0.2, 0.4, 0.5, 0.7]), abs=1e-12)
    rng_state = np.random.get_state()
    np.random.seed(7)  # rliable draws its indices from numpy's global generator
    boots = [hand_iqm(x[np.random.choice(len(x), (len(x), 1), replace=True)]) for _ in range(reps)]
    np.random.set_state(rng_state)
    low, high = np.percentile(boots, [2.5, 97.5])
    assert got["ci_low"] == pytest.approx(low, abs=1e-12)
    assert got["ci_high"] == pytest.approx(high, abs=1e-12)


def test_the_bootstrap_leaves_numpys_global_stream_where_it_was():
    np.random.seed(3)
    expected = np.random.rand()
    np.random.seed(3)
    stats.interval_estimates({"m": np.arange(6.0)}, reps=50)
    assert np.random.rand() == expected


def test_probability_of_improvement_by_hand():
    x, y = np.array([1.0, 2.0, 3.0]), np.array([0.5, 2.0, 2.5, 4.0])
    pairs = {(p["x"], p["y"]): p for p in stats.improvement_probabilities({"x": x, "y": y}, 200)}
    # P(X > Y) + ½ P(X = Y) over all 12 pairs: 1>0.5; 2>0.5, 2=2 (½); 3>0.5, 2, 2.5
    assert pairs[("x", "y")]["p"] == pytest.approx((1 + 1.5 + 3) / 12)
    assert pairs[("y", "x")]["p"] == pytest.approx(1 - (1 + 1.5 + 3) / 12)
    assert pairs[("x", "y")]["ci_low"] <= pairs[("x", "y")]["p"] <= pairs[("x", "y")]["ci_high"]


def test_one_seed_has_no_interval():
    row = stats.interval_estimates({"m": np.array([0.4])})["m"]
    assert row["iqm"] == 0.4 and math.isnan(row["ci_low"]) and math.isnan(row["ci_high"])


def test_normalised_scores_use_both_references_or_none():
    refs = {"standing still": -30.0, "P-controller (told the goal)": -10.0}
    assert stats.normaliser(refs) == (-30.0, -10.0)
    assert stats.normalise(np.array([-30.0, -20.0, -10.0]), (-30.0, -10.0)).tolist() == [
        0.0,
        0.5,
        1.0,
    ]
    assert stats.normaliser({"standing still": 143.0}) is None  # hopper: raw returns
    assert stats.normaliser({}) is None


def fake_sweep(root: Path, seeds: int, methods: dict[str, float]) -> Path:
    """A sweep directory whose runs' test returns are `level + seed offset` at 4 evaluations."""
    root.mkdir()
    env = "point-robot-goal-params-sparse"
    (root / "sweep.json").write_text(
        json.dumps({"envs": [env], "methods": list(methods), "seeds": list(range(seeds))})
    )
    (root / "references.json").write_text(
        json.dumps({env: {"standing still": 0.0, "P-controller (told the goal)": 20.0}})
    )
    for method, level in methods.items():
        for seed in range(seeds):
            run = root / env / method / f"seed{seed}"
            run.mkdir(parents=True)
            with (run / "progress.csv").open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["iteration", "env_steps", "eval/return_test"])
                for it in range(4):
                    w.writerow([it, 100 * (it + 1), level * (it + 1) / 4 + seed])
    return root


@pytest.mark.parametrize("seeds", [1, 5])
def test_drat_plot_writes_the_statistics_tables(cli, tmp_path, seeds):
    sweep = fake_sweep(tmp_path / "sweep", seeds, {"air": 30.0, "pearl": 4.0})
    cli("plot", sweep, "--reps", "200")
    md = (sweep / "summary.md").read_text()
    assert "## Statistics (rliable" in md and "normalised score" in md
    rows = {r["method"]: r for r in json.loads((sweep / "summary.json").read_text())}
    air = rows["air"]
    # last 3 evaluations of seed s: (15, 22.5, 30) + s → mean 22.5 + s, normalised by 20
    lasts = [(22.5 + s) / 20 for s in range(seeds)]
    assert air["iqm_last"] == pytest.approx(hand_iqm(np.array(lasts)))
    assert air["normalised"] is True
    assert (sweep / "plots" / "point-robot-goal-params-sparse-statistics.png").is_file()
    if seeds == 1:
        assert "(one seed: no CI)" in md
        assert air["iqm_last_ci"] == [None, None]
    else:
        assert "(one seed: no CI)" not in md
        low, high = air["iqm_last_ci"]
        assert low <= air["iqm_last"] <= high
        assert air["p_improvement_auc"]["pearl"][0] == 1.0  # every air run beats every pearl run
        assert "P(row > column)" in md
