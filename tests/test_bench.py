"""`drat bench --preset`: the PEARL update at a preset's sizes, its JSON; and the GEMM
count it divides by (bench.pearl_update_gemms) against the networks it describes."""

from __future__ import annotations

import json

import pytest


@pytest.mark.slow
def test_bench_preset_cpu_quick_writes_its_json(cli, tmp_path):
    out = cli("bench", "--preset", "cpu", "--quick", "--out", tmp_path).output
    assert "Traceback" not in out
    result = json.loads((tmp_path / "pearl_cpu.json").read_text())
    up = result["updates"]
    assert up["preset"] == "cpu" and up["sizes"]["net_size"] == 64
    assert up["sizes"]["embedding_batch_size"] == 256  # the sparse family's cpu setting
    assert set(up["threads"]) == {"1", "2"}
    for r in up["threads"].values():
        assert r["gradient_steps_per_s"] > 0
        assert 0 < r["fraction_of_own_gemm_rate"] and 0 < r["fraction_of_square_gemm_rate"]
        own, square = r["own_gemm_rate_gflops"], r["square_gemm_rate_gflops"]
        assert r["own_over_square"] == pytest.approx(own / square)
        assert r["fraction_of_square_gemm_rate"] == pytest.approx(
            r["fraction_of_own_gemm_rate"] * r["own_over_square"]
        )


def test_bench_rejects_an_unknown_preset(cli, tmp_path):
    out = cli("bench", "--preset", "huge", "--out", tmp_path, expect=2).output
    assert "huge" in out and "Traceback" not in out


def test_overhead_benchmark_builds_each_method_with_its_own_settings():
    """bench_overhead compares `air` and `drat` as a sweep runs them: the cpu preset and
    each method's `settings` (drat's dr2 trace, the paper AIR's pool for drat-paper)."""
    from drat_cli.bench import overhead_config

    env = "point-robot-goal-params-sparse"
    drat = overhead_config(env, "drat", None)
    assert (drat.target.name, drat.target.trace) == ("dr2", "retrace")
    assert drat.base.num_train_steps_per_itr == 300  # the cpu preset's, not a fixed count
    assert drat.transfer.batch_size == 32
    air = overhead_config(env, "air", 30)
    assert (air.relabel.name, air.target.name) == ("air", "td")
    assert air.base.num_train_steps_per_itr == 30
    assert air.transfer.batch_size == drat.transfer.batch_size
    paper = overhead_config(env, "drat-paper", None)
    assert paper.relabel.pool_size == 0 and air.relabel.pool_size == 40
