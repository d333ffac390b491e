"""Scores and the diagnostics that explain them, per method of a sweep, as a markdown table.

    .venv/bin/python bench/diagnostics_table.py SWEEP [--out SWEEP/diagnostics.json]

For every env × method of SWEEP (a `drat sweep` folder, or one assembled with the same
layout and sweep.json): the test-return scores of `drat plot` (final, mean of the last
three evaluations, AUC) and, averaged over the last quarter of each run's iterations, the
mean and median w_d, the fractions of w_d at its lower and upper clip, ρ_l, the between-task
spread τ, the held-out NLL of p_ψ, the value errors |mean V̂ − MC return| of V_DR and V and
their signed versions, and, where the run logged `run.diagnose_every`'s check, the signed
bias of V̂ and of the target against the simulator's Monte-Carlo V_j^π.
Every entry is mean ± std over seeds; a dash where the method does not log the key.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from drat_cli.scores import run_scores, sweep_runs

DIAGNOSTICS = {
    "w_d mean": "target/w_d_mean",
    "w_d median": "target/w_d_q50",
    "w_d at ρ_l": "target/w_d_frac_clipped_low",
    "w_d at ρ_max": "target/w_d_frac_clipped_high",
    "ρ_l": "target/rho_l",
    "τ": "target/tau_mean",
    "p_ψ held-out NLL": "dynamics/heldout_nll_mean",
    "V_DR error": "diag/value_error_dr",
    "V error": "diag/value_error_v",
    "V_DR bias": "diag/value_bias_dr",
    "V bias": "diag/value_bias_v",
    "V bias vs truth": "diag/true_bias_v",
    "target bias vs truth": "diag/true_bias_target",
}
SCORES = {"final": "final", "last 3": "last", "AUC": "auc"}


def tail_mean(rows: list[dict[str, float]], key: str, fraction: float = 0.25) -> float:
    """Mean of `key` over the last `fraction` of a run's iterations (NaN rows skipped)."""
    vals = [r[key] for r in rows if key in r and not math.isnan(r[key])]
    if not vals:
        return math.nan
    k = max(1, math.ceil(len(vals) * fraction))
    return float(np.mean(vals[-k:]))


def mean_std(values: list[float]) -> tuple[float, float] | None:
    vals = [v for v in values if not math.isnan(v)]
    if not vals:
        return None
    return float(np.mean(vals)), float(np.std(vals))


def fmt(ms: tuple[float, float] | None) -> str:
    if ms is None:
        return "–"
    m, s = ms
    digits = 2 if max(abs(m), abs(s)) < 100 else 0
    return f"{m:.{digits}f} ± {s:.{digits}f}"


def table(sweep: Path) -> tuple[str, dict]:
    data = sweep_runs(sweep)
    out: dict = {}
    lines = []
    cols = [*SCORES, *DIAGNOSTICS]
    lines.append("| env | method | seeds | " + " | ".join(cols) + " |")
    lines.append("|" + "---|" * (len(cols) + 3))
    for env, methods in data.items():
        for method, runs in methods.items():
            scores = [run_scores(r) for r in runs]
            row: dict[str, tuple[float, float] | None] = {}
            for label, key in SCORES.items():
                row[label] = mean_std([s[key] for s in scores if s is not None])
            for label, key in DIAGNOSTICS.items():
                row[label] = mean_std([tail_mean(r, key) for r in runs])
            out.setdefault(env, {})[method] = {"seeds": len(runs), **row}
            cells = " | ".join(fmt(row[c]) for c in cols)
            lines.append(f"| {env} | {method} | {len(runs)} | {cells} |")
    return "\n".join(lines), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    text, data = table(args.sweep)
    print(text)
    out = args.out or args.sweep / "diagnostics.json"
    out.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
