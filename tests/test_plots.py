"""drat plot's w_d figure: drawn from hand-made progress.csv files, only where the columns are."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from drat_cli import plots

QUANTILES = [f"target/w_d_q{q:02d}" for q in (5, 25, 50, 75, 95)]
CLIPS = ["target/w_d_frac_clipped_low", "target/w_d_frac_clipped_high"]


def write_progress(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        for r in rows:
            writer.writerow(
                {k: "" if isinstance(v, float) and math.isnan(v) else v for k, v in r.items()}
            )


def base_rows(n, step=100.0, offset=0.0):
    return [
        {"iteration": i, "env_steps": step * (i + 1) + offset, "eval/return_test": float(i)}
        for i in range(n)
    ]


def w_d_rows(n, shift, nan_at=()):
    """w_d quantiles q/100 + shift (NaN at the iterations `nan_at`: no transfer yet) and
    clip fractions 0.1 · i + shift / 10."""
    rows = base_rows(n, offset=shift)
    for i, r in enumerate(rows):
        for key, q in zip(QUANTILES, (5, 25, 50, 75, 95), strict=True):
            r[key] = math.nan if i in nan_at else q / 100 + shift
        r[CLIPS[0]] = 0.1 * i + shift / 10
        r[CLIPS[1]] = 0.05 * i
    return rows


def test_w_d_curves_average_over_seeds_by_hand():
    runs = [plots_rows(w_d_rows(4, 0.0, nan_at=(0,))), plots_rows(w_d_rows(3, 0.2))]
    c = plots.w_d_curves(runs)
    assert c is not None and c["seeds"] == 2
    # iterations both seeds have (3), minus iteration 0 where seed 0's quantiles are NaN
    np.testing.assert_allclose(c["x"], [200.1, 300.1])  # mean env steps (offsets 0, 0.2)
    np.testing.assert_allclose(c["quantiles"][50], [0.6, 0.6])  # (0.5 + 0.7) / 2
    np.testing.assert_allclose(c["quantiles"][5], [0.15, 0.15])
    np.testing.assert_allclose(c["quantiles"][95], [1.05, 1.05])
    # the clip fractions are finite at iteration 0 too: their own mask
    np.testing.assert_allclose(c["x_clips"], [100.1, 200.1, 300.1])
    np.testing.assert_allclose(c["clips"][CLIPS[0]], [0.01, 0.11, 0.21])
    np.testing.assert_allclose(c["clips"][CLIPS[1]], [0.0, 0.05, 0.1])
    assert plots.w_d_curves([plots_rows(base_rows(3))]) is None  # no quantile columns


def test_w_d_curves_without_clip_columns():
    """drae with kernel: one logs quantiles but no clip fractions: the bands alone."""
    rows = [{k: v for k, v in r.items() if k not in CLIPS} for r in w_d_rows(3, 0.0)]
    c = plots.w_d_curves([plots_rows(rows)])
    assert c is not None and c["clips"] == {} and len(c["x"]) == 3


def plots_rows(rows):
    """Rows as read_progress gives them (floats, NaN for empty cells)."""
    return [{k: float(v) for k, v in r.items()} for r in rows]


@pytest.mark.plots
def test_run_plot_draws_w_d_only_with_the_columns(tmp_path):
    with_cols, without = tmp_path / "drat", tmp_path / "pearl"
    write_progress(with_cols / "progress.csv", w_d_rows(4, 0.0, nan_at=(0,)))
    write_progress(without / "progress.csv", base_rows(4))
    assert with_cols / "plots" / "w_d.png" in plots.plot_run(with_cols)
    assert (with_cols / "plots" / "w_d.png").stat().st_size > 0
    written = plots.plot_run(without)
    assert (without / "plots" / "returns.png") in written
    assert not (without / "plots" / "w_d.png").exists()


def test_sweep_plot_draws_w_d_per_env_for_the_methods_that_log_it(tmp_path):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    spec = {"envs": ["env-a", "env-b"], "methods": ["drat", "pearl"], "seeds": [0, 1]}
    (sweep / "sweep.json").write_text(json.dumps(spec))
    for seed in (0, 1):
        write_progress(
            sweep / "env-a" / "drat" / f"seed{seed}" / "progress.csv", w_d_rows(5, 0.1 * seed)
        )
        for env in ("env-a", "env-b"):
            write_progress(sweep / env / "pearl" / f"seed{seed}" / "progress.csv", base_rows(5))
    written = plots.plot_sweep(sweep, reps=100)
    assert sweep / "plots" / "env-a-w_d.png" in written
    assert (sweep / "plots" / "env-a-w_d.png").stat().st_size > 0
    assert not (sweep / "plots" / "env-b-w_d.png").exists()  # only pearl there: no w_d
    assert (sweep / "plots" / "env-b-returns.png").is_file()


def test_pre_update_scores_for_the_methods_that_adapt_at_evaluation(tmp_path):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    spec = {"envs": ["env-a"], "methods": ["maml", "pearl"], "seeds": [0, 1]}
    (sweep / "sweep.json").write_text(json.dumps(spec))
    for seed in (0, 1):
        rows = base_rows(4)  # post-update returns 0, 1, 2, 3
        for r in rows:  # pre-update: iteration i → i / 2 − seed, not evaluated at i = 1
            r["eval/return_test_pre"] = (
                math.nan if r["iteration"] == 1 else r["iteration"] / 2 - seed
            )
        write_progress(sweep / "env-a" / "maml" / f"seed{seed}" / "progress.csv", rows)
        write_progress(sweep / "env-a" / "pearl" / f"seed{seed}" / "progress.csv", base_rows(4))
    plots.plot_sweep(sweep, reps=100)
    rows = {r["method"]: r for r in json.loads((sweep / "summary.json").read_text())}
    assert rows["maml"]["final_mean"] == 3.0 and rows["maml"]["final_std"] == 0.0
    # pre-update finals 1.5 and 0.5; last three evaluations (0, 1, 1.5) − seed: 5/6, −1/6
    assert rows["maml"]["pre_final_mean"] == pytest.approx(1.0)
    assert rows["maml"]["pre_final_std"] == pytest.approx(0.5)
    assert rows["maml"]["pre_last_mean"] == pytest.approx(1 / 3)
    assert rows["maml"]["pre_first_mean"] == pytest.approx(-0.5)
    assert not any(k.startswith("pre_") for k in rows["pearl"])
    md = (sweep / "summary.md").read_text()
    before, after = md.split("## Statistics")[0].split("Before adapting (pre-update test return):")
    assert "| env-a | pearl | 2 |" in before and "| env-a | maml | 2 |" in before
    assert "| env-a | maml | 2 | -0.500 ± 0.500 | 1.000 ± 0.500 |" in after
    assert "pearl" not in after


def test_a_sweep_plotted_while_it_runs_leaves_out_and_lists_the_unfinished_runs(tmp_path):
    """A run whose config asks for more iterations than it has logged is not scored (its
    partial AUC would count, and its length would cut the family's curves); summary.md
    names it. A hand-made run without config.yaml counts as it is."""
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    spec = {"envs": ["env-a"], "methods": ["pearl"], "seeds": [0, 1, 2]}
    (sweep / "sweep.json").write_text(json.dumps(spec))
    for seed, (done, planned) in enumerate(((6, 6), (3, 6), (6, None))):
        run = sweep / "env-a" / "pearl" / f"seed{seed}"
        write_progress(run / "progress.csv", base_rows(done, offset=seed))
        if planned is not None:
            (run / "config.yaml").write_text(f"run:\n  iterations: {planned}\n  seed: {seed}\n")
    left_out: list[str] = []
    plots.plot_sweep(sweep, reps=100, left_out=left_out)
    assert left_out == ["env-a · pearl · seed 1 (3/6)"]
    row = json.loads((sweep / "summary.json").read_text())[0]
    assert row["seeds"] == 2 and row["final_mean"] == 5.0  # seeds 0 and 2, 6 iterations each
    assert (
        "Left out, unfinished (iterations done / planned): env-a · pearl · seed 1 (3/6)."
        in (sweep / "summary.md").read_text()
    )
