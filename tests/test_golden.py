"""No number changes under refactoring: smoke runs reproduce the progress.csv recorded on main.

The fixtures in tests/fixtures/golden/ were written by
`drat train --env ENV --method M --preset smoke --seed 3 run.iterations=3` before the transfer
component was pulled out of the PEARL base; every column they hold but the timings must be
identical (on another CPU, a float within round-off: fixtures/golden/README.md). Columns
added since (the learner's gradient norms `grad/*`, new diagnostics) are not compared.
Only a deliberate change of the numbers refreshes a fixture, in its own commit:
so far the recursive targets' (`ist`, `dr`, `drat`) for equal transferred-row budgets,
`hfr` when it began to move relabelled trajectories (`relabel.move=true`, its default), and
every method with transferred rows when they began to train V and the policy too
(`base.transfer_losses=all`) and AIR began to break ties by advantage (the fair baselines
of docs/results.md, "A dynamics weight that carries information, and a fair comparison"). When
`drat` took the `drae-mb` target, its fixtures became `drat-paper`'s (AIR + `drae`, the
same numbers) and `drat` got new ones. When AIR began to run as Generalized Hindsight does
(every new trajectory a candidate, a FIFO pool per target, V(s0, z) = min Q at the
deterministic action, `min_return: 0` on sparse families) and windows began to cover every
step index equally (`base.transfer_window_starts: steps`), the fixtures of the methods that
use them were refreshed: sparse `air`, `dr`, `drat`, `ist` and hopper `air`, `drat`;
`drat-paper` keeps the old settings (its registry YAML's `settings`), so its fixtures stand.
When `drat` took the `dr2` target with `trace: retrace` (the target `drat estimate` judged
closest to the truth, docs/results.md), its two fixtures (sparse, hopper) were refreshed.
A fixture `ENV-M.VARIANT.csv` is the same run with the overrides `VARIANTS[VARIANT]`: `hfr.copy`
holds the numbers `hfr` recorded before moves existed, and `M.before11` the numbers before
those fair baselines (the variant's name, kept with its fixtures), which the keys in
`VARIANTS` (and `AIR_BEFORE11`) keep: these also restore AIR's one candidate per task
without a pool and the windows that fit inside.
Three representative methods run in `make test`; the whole set is `slow`.
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from conftest import assert_matches_recorded, progress_numbers

GOLDEN = Path(__file__).parent / "fixtures" / "golden"
VARIANTS = {
    # hfr as it was: relabelled copies, not moves, training the Q loss only
    "copy": ("relabel.move=false", "base.transfer_losses=critic"),
    # before the fair baselines (docs/results.md): transferred rows in the Q loss only,
    # AIR's ties by raw return (the tie-break key exists for the air relabeler only); and
    # windows that fit inside their trajectory, as before equal step coverage
    "before11": ("base.transfer_losses=critic", "base.transfer_window_starts=inside"),
}
# AIR before: ties by raw return, one candidate per task, no pool, no min_return
AIR_BEFORE11 = (
    "relabel.tie_break=return",
    "relabel.candidates=per_task",
    "relabel.pool_size=0",
    "relabel.min_return=null",
)
ALL = sorted(p.stem for p in GOLDEN.glob("*.csv"))
FAST = {
    "point-robot-goal-params-sparse-drat",
    "point-robot-goal-params-sparse-drat-paper",
    "point-robot-goal-params-sparse-htr",
    "hopper-params-drat",
}


def split_name(run_name: str) -> tuple[str, str]:
    """ENV-METHOD → (ENV, METHOD), METHOD the longest registered method name that ends it."""
    from drat_cli.config import registry_names

    methods = sorted(registry_names("methods"), key=len, reverse=True)
    method = next(m for m in methods if run_name.endswith(f"-{m}"))
    return run_name[: -len(method) - 1], method


def uses_air(env: str, method: str) -> bool:
    from drat_cli.methods import method_plugins

    return method_plugins(method, env)[0] == "air"


def _case(name: str):
    return pytest.param(name, marks=() if name in FAST else pytest.mark.slow, id=name)


@pytest.mark.parametrize("name", [_case(n) for n in ALL])
def test_smoke_run_reproduces_recorded_progress(cli, tmp_path, name):
    run_name, _, variant = name.partition(".")
    env, method = split_name(run_name)
    run = tmp_path / "run"
    cli(
        "train",
        "--env",
        env,
        "--method",
        method,
        "--preset",
        "smoke",
        "--seed",
        "3",
        "--run-dir",
        run,
        "--quiet",
        "run.iterations=3",
        *VARIANTS[variant] if variant else (),
        *(AIR_BEFORE11 if variant == "before11" and uses_air(env, method) else ()),
    )
    with (GOLDEN / f"{name}.csv").open(newline="") as fh:
        expected = list(csv.DictReader(fh))
    assert_matches_recorded(progress_numbers(run), expected)


def test_the_recorded_comparison_allows_cross_cpu_round_off_only():
    row = {"loss/qf": "9793.465494791666", "env_steps": "190000", "method": "drat"}
    assert_matches_recorded([dict(row, **{"loss/qf": "9793.981770833334"})], [row])  # 5.3e-5
    # over 1e-3 relative, an integer column off by one, a text: refused
    for changed in ({"loss/qf": "9810.0"}, {"env_steps": "190001"}, {"method": "air"}):
        with pytest.raises(AssertionError, match="row 0"):
            assert_matches_recorded([dict(row, **changed)], [row])
    with pytest.raises(AssertionError):
        assert_matches_recorded([{"env_steps": "190000"}], [row])  # a recorded column missing
    tiny = {"loss/outer_first": "-1.49e-09"}
    assert_matches_recorded([tiny], [{"loss/outer_first": "1.63e-08"}])  # zero up to round-off
