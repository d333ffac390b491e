"""`drat estimate`'s full grid over several seeds: mean ± std of each target's RMSE / spread.

    .venv/bin/python bench/estimate_grid.py RUN_DIR [RUN_DIR ...] --out PREFIX

Each RUN_DIR holds one `drat estimate` run's estimate.json (one seed, every target ×
mismatch level × critic noise η). Writes PREFIX.md (one table per η: rows the targets,
columns the mismatch levels, mean ± std over the runs; the truth's standard error per run
below) and PREFIX.json (the same numbers, with each run's values).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def load(run: Path) -> dict:
    return json.loads((run / "estimate.json").read_text())


def cells(runs: list[dict]) -> dict[str, dict[tuple[float, float], list[float]]]:
    """target → (mismatch, η) → RMSE / spread per run."""
    out: dict[str, dict[tuple[float, float], list[float]]] = {}
    for run in runs:
        for level in run["levels"]:
            for r in level["results"]:
                key = (float(r["mismatch"]), float(r["eta"]))
                out.setdefault(r["target"], {}).setdefault(key, []).append(float(r["rel_rmse"]))
    return out


def fmt(values: list[float], n_runs: int) -> str:
    mean, std = float(np.mean(values)), float(np.std(values))
    digits = 3 if mean < 10 else 0
    if len(values) == 1:
        return f"{mean:.{digits}f} (1 seed)" if n_runs > 1 else f"{mean:.{digits}f}"
    text = f"{mean:.{digits}f} ± {std:.{digits}f}"
    return text if len(values) == n_runs else f"{text} ({len(values)} seeds)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    runs = [load(r) for r in args.runs]
    envs = {r["env"] for r in runs}
    if len(envs) != 1:
        raise SystemExit(f"runs of several families: {sorted(envs)}")
    table = cells(runs)
    mismatch = sorted({m for t in table.values() for m, _ in t})
    etas = sorted({e for t in table.values() for _, e in t})
    lines = [
        f"`drat estimate` grid, {envs.pop()}, seeds {', '.join(str(r['seed']) for r in runs)}:"
        " RMSE / spread of the critic targets of transferred rows, mean ± std over seeds.",
        "",
    ]
    for eta in etas:
        lines += [f"η = {eta}", "", "| target | " + " | ".join(f"m{m:g}" for m in mismatch) + " |"]
        lines.append("|---|" + "---:|" * len(mismatch))
        for target, by_cell in table.items():
            row = [
                fmt(by_cell[(m, eta)], len(runs)) if (m, eta) in by_cell else "–" for m in mismatch
            ]
            lines.append(f"| {target} | " + " | ".join(row) + " |")
        lines.append("")
    lines.append("Truth standard error / spread per run and level (K rollouts a state):")
    lines.append("")
    for run in runs:
        parts = []
        for level in run["levels"]:
            truth = level["truth"]
            se = truth.get("q_se_rms_over_spread", truth.get("se_over_spread"))
            parts.append(f"m{level['mismatch']:g}: K {truth.get('k')}, SE {se:.3f}")
        lines.append(f"- seed {run['seed']}: " + "; ".join(parts))
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    summary = {
        t: {
            f"m{m:g}_eta{e:g}": {"mean": float(np.mean(v)), "std": float(np.std(v)), "runs": v}
            for (m, e), v in by_cell.items()
        }
        for t, by_cell in table.items()
    }
    args.out.with_suffix(".json").write_text(json.dumps(summary, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
