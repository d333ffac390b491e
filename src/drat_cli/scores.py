"""Scores of runs and sweeps, and a sweep's summary tables (summary.md, summary.json).

A run's test-return scores (`run_scores`: first, final, the mean of the last LAST_K
evaluations, AUC), their mean and std over seeds per family and method (`summarise`), the
rliable statistics of every family (`sweep_statistics`, drat_cli.stats) and the files
`drat plot` writes beside a sweep's plots (`write_summary`). Everything is read from the
runs' progress.csv files (`sweep_runs`); the drawing is drat_cli.plots.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drat_cli import stats as rl_stats
from drat_cli.json_safe import json_safe  # NaN (a CI of one seed) as null
from drat_cli.logging import read_progress


def planned_iterations(run_dir: Path) -> int | None:
    """The iterations a run's saved config.yaml asks for; None without one (a folder
    assembled by hand from progress.csv files)."""
    import yaml

    path = run_dir / "config.yaml"
    if not path.is_file():
        return None
    try:
        run = (yaml.safe_load(path.read_text()) or {}).get("run") or {}
        return int(run["iterations"])
    except (yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError):
        return None


def sweep_runs(
    sweep_dir: Path, left_out: list[str] | None = None
) -> dict[str, dict[str, list[list[dict[str, float]]]]]:
    """env → method → list (over seeds) of progress rows of the sweep's finished runs.

    A run whose config.yaml asks for more iterations than its progress.csv has (still
    training, or stopped) is left out, and its label appended to `left_out`: its
    unfinished curve would cut its family's curves to its length and score a partial AUC.
    """
    import json

    spec = json.loads((sweep_dir / "sweep.json").read_text())
    out: dict[str, dict[str, list]] = {}
    for env in spec["envs"]:
        for method in spec["methods"]:
            seeds = spec["seeds"]  # a list, or a count N (sweeps before --seeds took lists)
            for seed in range(seeds) if isinstance(seeds, int) else seeds:
                run = sweep_dir / env / method / f"seed{seed}"
                path = run / "progress.csv"
                if not path.is_file():
                    continue
                rows = read_progress(path)
                planned = planned_iterations(run)
                if planned is not None and len(rows) < planned:
                    if left_out is not None:
                        left_out.append(f"{env} · {method} · seed {seed} ({len(rows)}/{planned})")
                    continue
                if rows:
                    out.setdefault(env, {}).setdefault(method, []).append(rows)
    return out


LAST_K = 3  # evaluations averaged into the "last" score: one evaluation is noisy


RETURN_KEY = "eval/return_test"
# the unadapted (pre-update) test return of bases that adapt at evaluation (maml, mql)
PRE_RETURN_KEY = "eval/return_test_pre"


def run_scores(rows: list[dict[str, float]], key: str = RETURN_KEY) -> dict[str, float] | None:
    """One run's test-return scores: first and final evaluation, the mean of the last
    LAST_K evaluations, and the area under the curve over env steps divided by its span
    (the mean return over steps). None for a run that has not evaluated yet."""
    import numpy as np

    pts = [(x["env_steps"], x[key]) for x in rows if not math.isnan(x.get(key, math.nan))]
    if not pts:
        return None
    s, v = np.array(pts).T
    auc = np.trapezoid(v, s) / (s[-1] - s[0]) if len(s) > 1 else v[-1]
    return {
        "first": float(v[0]),
        "final": float(v[-1]),
        "last": float(v[-LAST_K:].mean()),
        "auc": float(auc),
    }


SCORES = ("first", "final", "last", "auc")


def summarise(data: dict) -> list[dict]:
    """run_scores per env and method, as mean and std over seeds, and each run's own
    scores (`per_run`: score → one value per finished run, in the sweep's seed order), so
    that statistics over several sweeps can be formed later without their run folders;
    methods that log the pre-update return also get `pre_<score>_mean` / `_std` (the
    return before adapting)."""
    import numpy as np

    rows = []
    for env, methods in data.items():
        for method, runs in methods.items():
            scores = [x for x in (run_scores(r) for r in runs) if x is not None]
            if not scores:
                continue
            row: dict = {"env": env, "method": method, "seeds": len(scores)}
            pre = [x for x in (run_scores(r, PRE_RETURN_KEY) for r in runs) if x is not None]
            for prefix, found in (("", scores), ("pre_", pre)):
                if not found:
                    continue
                for key in SCORES:
                    vals = [x[key] for x in found]
                    row[f"{prefix}{key}_mean"] = float(np.mean(vals))
                    row[f"{prefix}{key}_std"] = float(np.std(vals))
            row["per_run"] = {key: [x[key] for x in scores] for key in SCORES}
            rows.append(row)
    return rows


def summary_markdown(rows: list[dict]) -> str:
    """summary.md: the test-return scores, and a second table of the pre-update scores of
    the methods that adapt at evaluation."""
    head = (
        "| env | method | seeds | first evaluation | final evaluation "
        f"| mean of the last {LAST_K} | AUC (mean return over steps) |"
    )
    lines = [head, "|---|---|---|---|---|---|---|"]
    pre_lines: list[str] = []
    for r in rows:
        for prefix, out in (("", lines), ("pre_", pre_lines)):
            if f"{prefix}final_mean" not in r:
                continue
            cells = " | ".join(
                f"{r[f'{prefix}{k}_mean']:.3f} ± {r[f'{prefix}{k}_std']:.3f}" for k in SCORES
            )
            out.append(f"| {r['env']} | {r['method']} | {r['seeds']} | {cells} |")
    if pre_lines:
        lines += ["", "Before adapting (pre-update test return):", "", *lines[:2], *pre_lines]
    return "\n".join(lines) + "\n"


def read_references(sweep_dir: Path) -> dict[str, dict[str, float]]:
    """Optional horizontal lines per family from SWEEP/references.json:
    {"env": {"label": return, ...}}, e.g. bench/reference_policies.py's policies."""
    import json

    path = sweep_dir / "references.json"
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
        return {e: {str(k): float(v) for k, v in d.items()} for e, d in data.items()}
    except (ValueError, AttributeError, TypeError) as exc:
        raise ValueError(
            f"{path}: expected {{env: {{label: number}}}} ({exc}); fix or delete the file."
        ) from None


def sweep_statistics(
    data: dict, references: dict[str, dict[str, float]], reps: int = rl_stats.BOOTSTRAP_REPS
) -> dict[str, Any]:
    """drat_cli.stats.family_statistics of every family of a sweep, from run_scores."""
    out = {}
    for env, methods in data.items():
        scores: dict[str, dict[str, list[float]]] = {}
        for method, runs in methods.items():
            found = [x for x in (run_scores(r) for r in runs) if x is not None]
            if found:
                scores[method] = {k: [x[k] for x in found] for k in rl_stats.SCORED}
        if scores:
            out[env] = rl_stats.family_statistics(scores, references.get(env, {}), reps)
    return out


def add_statistics(rows: list[dict], stats: dict[str, Any]) -> None:
    """Each summary row gains its method's IQM and CI per score (`iqm_auc`, `iqm_auc_ci`,
    ...), whether they are normalised, and its probabilities of improvement over the
    family's other methods (`p_improvement_auc`: {other: [p, ci_low, ci_high]})."""
    for row in rows:
        fam = stats.get(row["env"])
        if fam is None:
            continue
        row["normalised"] = fam["normalised"]
        for score, s in fam["scores"].items():
            r = s["iqm"].get(row["method"])
            if r is None:
                continue
            row[f"iqm_{score}"] = r["iqm"]
            row[f"iqm_{score}_ci"] = [r["ci_low"], r["ci_high"]]
            row[f"p_improvement_{score}"] = {
                p["y"]: [p["p"], p["ci_low"], p["ci_high"]]
                for p in s["improvement"]
                if p["x"] == row["method"]
            }


def summary_tables(
    data: dict, references: dict[str, dict[str, float]], reps: int = rl_stats.BOOTSTRAP_REPS
) -> tuple[list[dict], dict[str, Any]]:
    """A sweep's summary rows (`summarise`, each with its family's statistics:
    `add_statistics`) and the statistics themselves (`sweep_statistics`)."""
    rows = summarise(data)
    stats = sweep_statistics(data, references, reps)
    add_statistics(rows, stats)
    return rows, stats


def write_summary(
    sweep_dir: Path,
    rows: list[dict],
    stats: dict[str, Any],
    reps: int = rl_stats.BOOTSTRAP_REPS,
    left_out: Sequence[str] = (),
) -> list[Path]:
    """summary.json (the rows, NaN as null) and summary.md (the score tables, a line on the
    unfinished runs left out, then the statistics' tables) in `sweep_dir`; the paths
    written."""
    (sweep_dir / "summary.json").write_text(json.dumps(json_safe(rows), indent=2) + "\n")
    note = ""
    if left_out:
        note = f"\nLeft out, unfinished (iterations done / planned): {'; '.join(left_out)}.\n"
    (sweep_dir / "summary.md").write_text(
        summary_markdown(rows) + note + "\n" + rl_stats.statistics_markdown(stats, reps)
    )
    return [sweep_dir / "summary.md", sweep_dir / "summary.json"]
