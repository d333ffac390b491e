"""MQL's rows beside issue 26's recorded comparisons (docs/results.md), from per-seed scores.

    .venv/bin/python bench/mql_beside_i26.py

The pearl, air, drat and hfr runs of issue 26 (seeds 6–10) are no longer on disk.
docs/results.md records their per-seed raw AUC and last-3 scores, and this script takes
those. MQL's scores come from sweeps/i26-mql-{sparse,hopper}-all/summary.json
(`per_run`). The script then runs the same rliable statistics as `drat plot`
(drat_cli.stats, 2000 replications, bootstrap seed 0, scores normalised by the family's
references where it has two) on all the methods of a family. It prints the IQMs, with
their CIs, and MQL's probabilities of improvement, and writes them to
docs/results/issue26-mql.json. The recorded methods' IQMs come out as docs/results.md
states them, up to the rounding of their per-seed scores.
"""

from __future__ import annotations

import json
from pathlib import Path

from drat_cli import stats

# docs/results.md, "A comparison that can separate methods", seeds 6-10, per seed
RECORDED = {
    "point-robot-goal-params-sparse": {
        "pearl": {"auc": [0.35, 0.65, 1.08, 0.76, 1.00], "last": [0.41, 1.07, 0.78, 1.65, 1.47]},
        "air": {"auc": [0.82, 2.07, 1.01, 1.47, 1.23], "last": [2.78, 3.23, 1.57, 2.68, 2.10]},
        "drat": {"auc": [1.63, 1.68, 1.52, 1.32, 2.23], "last": [1.65, 1.62, 2.57, 3.29, 2.60]},
    },
    "hopper-params": {
        "pearl": {"auc": [199, 233, 215, 208, 226], "last": [250, 297, 278, 269, 276]},
        "hfr": {"auc": [233, 202, 206, 220, 221], "last": [294, 243, 255, 296, 265]},
        "drat": {"auc": [228, 220, 223, 199, 200], "last": [297, 275, 308, 264, 240]},
    },
}
SWEEPS = {
    "point-robot-goal-params-sparse": Path("sweeps/i26-mql-sparse-all"),
    "hopper-params": Path("sweeps/i26-mql-hopper-all"),
}
OUT = Path("docs/results/issue26-mql.json")


def print_score(score: str, s: dict, involving: str | None = None) -> list[dict]:
    """Print one score's IQMs with their CIs and its probabilities of improvement (only
    those of method `involving`, if given); returns the printed probabilities."""
    for m, r in s["iqm"].items():
        print(f"  {score} IQM {m}: {r['iqm']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]")
    shown = [p for p in s["improvement"] if involving is None or involving in (p["x"], p["y"])]
    for p in shown:
        ci = f"[{p['ci_low']:.2f}, {p['ci_high']:.2f}]"
        print(f"  {score} P({p['x']} > {p['y']}) = {p['p']:.2f} {ci}")
    return shown


def main() -> None:
    result = {}
    for env, sweep in SWEEPS.items():
        rows = json.loads((sweep / "summary.json").read_text())
        (row,) = [r for r in rows if r["method"] == "mql"]
        refs = json.loads((sweep / "references.json").read_text()).get(env, {})
        scores = {**RECORDED[env], "mql": {k: row["per_run"][k] for k in ("auc", "last")}}
        out = stats.family_statistics(scores, refs)
        fam: dict = {"normalised": out["normalised"], "mql_per_run": scores["mql"]}
        print(f"# {env} ({'normalised' if out['normalised'] else 'raw'} scores)")
        for score, s in out["scores"].items():
            fam[score] = {"iqm": s["iqm"], "improvement": print_score(score, s, "mql")}
        result[env] = fam
    OUT.write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
