"""drat sweep: the grid as processes, resumable; drat plot on a sweep directory."""

from __future__ import annotations

import json
import os

import pytest
from conftest import progress_numbers

GRID = (
    "--env",
    "point-robot",
    "--method",
    "pearl",
    "--method",
    "air",
    "--seeds",
    "1",
    "--preset",
    "smoke",
    "--jobs",
    "2",
)


@pytest.mark.processes
def test_sweep_runs_resumes_and_plots(cli, tmp_path, monkeypatch):
    sweep = tmp_path / "sweep"
    # every run is killed right after its first checkpoint: the sweep reports the failures
    monkeypatch.setenv("DRAT_FAULT", "after-checkpoint:0")
    out = cli("sweep", *GRID, "--sweep-dir", sweep, expect=2).output
    assert "2 run(s) of the sweep failed" in out
    assert len(progress_numbers(sweep / "point-robot" / "pearl" / "seed0")) == 1
    monkeypatch.delenv("DRAT_FAULT")
    air = sweep / "point-robot" / "air" / "seed0"
    cli("train", "--resume", air, "--quiet")  # one run finished outside the sweep
    before = os.stat(air / "progress.csv").st_mtime_ns
    out = cli("sweep", *GRID, "--sweep-dir", sweep).output  # resumes pearl from its checkpoint
    assert "2/2 runs finished" in " ".join(out.split())
    assert os.stat(air / "progress.csv").st_mtime_ns == before  # finished: skipped
    cli(
        "train",
        "--env",
        "point-robot",
        "--method",
        "pearl",
        "--seed",
        "0",
        "--preset",
        "smoke",
        "--quiet",
        "--run-dir",
        tmp_path / "alone",
        "run.threads=1",
    )
    pearl = sweep / "point-robot" / "pearl" / "seed0"
    assert progress_numbers(pearl) == progress_numbers(tmp_path / "alone")
    before = {r: os.stat(r / "progress.csv").st_mtime_ns for r in (air, pearl)}
    out = cli("sweep", *GRID, "--sweep-dir", sweep).output  # everything finished: skipped
    assert "2/2 runs finished" in " ".join(out.split())
    assert {r: os.stat(r / "progress.csv").st_mtime_ns for r in (air, pearl)} == before
    cli("plot", sweep, "--reps", "100")
    assert (sweep / "plots" / "point-robot-returns.png").is_file()
    rows = json.loads((sweep / "summary.json").read_text())
    assert {r["method"] for r in rows} == {"pearl", "air"}
    assert "| point-robot | pearl | 1 |" in (sweep / "summary.md").read_text()
    (sweep / "references.json").write_text('{"point-robot": [1]}')
    out = cli("plot", sweep, "--reps", "100", expect=2).output
    assert "references.json: expected" in " ".join(out.split())


def test_sweep_refuses_a_different_grid_in_the_same_folder(cli, tmp_path):
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "sweep.json").write_text(
        json.dumps({"envs": ["x"], "methods": ["y"], "seeds": 1, "preset": None, "overrides": []})
    )
    out = cli("sweep", *GRID, "--sweep-dir", sweep, expect=2).output
    assert "holds a different sweep" in out


def test_sweep_rejects_bad_names_before_starting(cli, tmp_path):
    out = cli(
        "sweep", "--env", "point-robot", "--method", "drta", "--sweep-dir", tmp_path / "s", expect=2
    ).output
    assert "unknown method 'drta'" in out and "'drat'" in out
    assert not (tmp_path / "s").exists()


def test_run_scores_by_hand():
    """first / final / mean of the last 3 / AUC over env steps, NaN rows (no eval) skipped."""
    from drat_cli.scores import run_scores, summarise

    nan = float("nan")
    returns = [(100, -10.0), (150, nan), (200, -6.0), (300, -4.0), (400, -2.0)]
    rows = [{"env_steps": s, "eval/return_test": v} for s, v in returns]
    scores = run_scores(rows)
    # trapezoid over (100,-10) (200,-6) (300,-4) (400,-2): (-800 - 500 - 300) / 300
    assert scores == {"first": -10.0, "final": -2.0, "last": -4.0, "auc": -1600.0 / 300.0}
    assert run_scores([{"env_steps": 1, "eval/return_test": nan}]) is None
    other = [{"env_steps": s, "eval/return_test": v + 2.0} for s, v in returns]
    (row,) = summarise({"e": {"m": [rows, other]}})
    assert row["seeds"] == 2 and row["final_mean"] == -1.0 and row["final_std"] == 1.0
    assert row["last_mean"] == -3.0 and row["first_std"] == 1.0
    assert row["per_run"]["final"] == [-2.0, 0.0] and row["per_run"]["first"] == [-10.0, -8.0]


def test_off_scale_picks_the_diverging_method_only():
    from drat_cli.plots import off_scale

    means = {"a": [-30, -28], "b": [-31, -27], "c": [-29, -26], "dr": [-300, -280]}
    assert off_scale(means) == ["dr"]
    assert off_scale({k: v for k, v in means.items() if k != "dr"}) == []
    assert off_scale({"a": [1.0], "dr": [-300.0]}) == []  # two methods: no majority to keep
    # methods that all sit at 0 (nothing learnt) are not off-scale from one another
    sitting = {"a": [0.0, 0.1, 0.0], "b": [0.0, 0.0, 0.05], "c": [0.01, 0.2, 0.0]}
    assert off_scale(sitting) == []


def test_references_file_is_read_or_rejected_clearly(tmp_path):
    import pytest

    from drat_cli.scores import read_references

    assert read_references(tmp_path) == {}
    (tmp_path / "references.json").write_text('{"e": {"standing still": -35.9}}')
    assert read_references(tmp_path) == {"e": {"standing still": -35.9}}
    (tmp_path / "references.json").write_text('{"e": ["x"]}')
    with pytest.raises(ValueError, match="references.json: expected"):
        read_references(tmp_path)
