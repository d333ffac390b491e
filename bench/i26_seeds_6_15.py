"""Issue 26's comparison on ten fresh seeds: the recorded seeds 6–10 beside new runs on 11–15.

    .venv/bin/python bench/i26_seeds_6_15.py

Seeds 6–10 chose nothing, and neither do seeds 11–15: they add five more seeds to the same
comparison, with the same settings, to narrow the CIs that five seeds left wide (DRaT
against AIR on the sparse family). The runs of seeds 6–10 are no longer on disk. Their
per-seed raw AUC and last-3 scores are the ones docs/results.md records
(bench/mql_beside_i26.py's RECORDED, rounded as recorded). The new runs' scores come from
sweeps/i26b-{sparse,hopper}-all/summary.json (`per_run`, in seed order), and each
family's references from the sweep's references.json. For each family the script runs
`drat plot`'s rliable statistics (drat_cli.stats: 2000 replications, bootstrap seed 0)
twice: on seeds 11–15 alone (a replication of the recorded table) and on all ten seeds.
It prints the IQMs with their CIs and every probability of improvement, and writes them
to docs/results/issue26-seeds6-15.json.

One extra arm joins the statistics of seeds 11–15 where its sweep exists: on hopper-params,
`drat` with the longer dynamics fit that `drat estimate` chose on seeds 0–2
(`transfer.dynamics_train_steps=500`, sweeps/i26b-hopper-dratfit-all), labelled
`drat-fit500`. It has no runs on seeds 6–10, so it is not in the pooled statistics.
MQL joins both on hopper-params where sweeps/i26b-hopper-mql-all exists (its seeds 6–10
as docs/results.md records them).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mql_beside_i26 import RECORDED, print_score

from drat_cli import stats

SWEEPS = {
    "point-robot-goal-params-sparse": Path("sweeps/i26b-sparse-all"),
    "hopper-params": Path("sweeps/i26b-hopper-all"),
}
# MQL's runs on hopper-params, seeds 6-10 (docs/results.md, "MQL on the same seeds") and
# 11-15 (their own sweep); on the sparse family MQL learns nothing and was not re-run
MQL_RECORDED = {
    "hopper-params": {"auc": [229, 196, 215, 263, 211], "last": [316, 228, 283, 294, 285]}
}
MQL_SWEEPS = {"hopper-params": Path("sweeps/i26b-hopper-mql-all")}
EXTRA = {"hopper-params": ("drat-fit500", Path("sweeps/i26b-hopper-dratfit-all"), "drat")}
OUT = Path("docs/results/issue26-seeds6-15.json")
SCORED = ("auc", "last")


def new_scores(
    sweep: Path, env: str, methods: set[str] | None = None
) -> dict[str, dict[str, list[float]]]:
    """method → score → the sweep's runs' values, in seed order (only `methods`, by default
    those recorded for seeds 6–10)."""
    rows = json.loads((sweep / "summary.json").read_text())
    keep = set(RECORDED[env]) if methods is None else methods
    return {
        r["method"]: {k: [float(x) for x in r["per_run"][k]] for k in SCORED}
        for r in rows
        if r["env"] == env and r["method"] in keep
    }


def report(label: str, scores: dict[str, dict[str, list[float]]], refs: dict) -> dict[str, Any]:
    out = stats.family_statistics(scores, refs)
    seeds = {m: len(v["auc"]) for m, v in scores.items()}
    print(f"## {label} ({'normalised' if out['normalised'] else 'raw'} scores; seeds {seeds})")
    result: dict[str, Any] = {"normalised": out["normalised"], "seeds": seeds}
    for score, s in out["scores"].items():
        result[score] = {"iqm": s["iqm"], "improvement": print_score(score, s)}
    return result


def main() -> None:
    result: dict[str, Any] = {}
    for env, sweep in SWEEPS.items():
        if not (sweep / "summary.json").is_file():
            print(f"# {env}: {sweep}/summary.json is missing (run drat plot {sweep}); skipped")
            continue
        refs = json.loads((sweep / "references.json").read_text()).get(env, {})
        new = new_scores(sweep, env)
        recorded = dict(RECORDED[env])
        mql_sweep = MQL_SWEEPS.get(env)
        if mql_sweep is not None and (mql_sweep / "summary.json").is_file():
            new.update(new_scores(mql_sweep, env, {"mql"}))
            recorded["mql"] = MQL_RECORDED[env]
        pooled = {
            m: {k: [*recorded[m][k], *new[m][k]] for k in SCORED} for m in recorded if m in new
        }
        print(f"# {env}")
        arms = dict(new)
        if env in EXTRA and (EXTRA[env][1] / "summary.json").is_file():
            label, extra_sweep, method = EXTRA[env]
            arms[label] = new_scores(extra_sweep, env, {method})[method]
        result[env] = {
            "new_per_run": arms,
            "seeds_11_15": report("seeds 11-15", arms, refs),
            "seeds_6_15": report("seeds 6-15", pooled, refs),
        }
    OUT.write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
