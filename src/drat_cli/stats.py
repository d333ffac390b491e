"""Honest statistics over few seeds (Agarwal et al., "Deep RL at the edge of the
statistical precipice", NeurIPS 2021), computed with their `rliable` package.

Per family and score (the AUC of the test-return curve, the mean of the last three
evaluations), each method gets the interquartile mean (IQM) of its normalised scores over
seeds with a 95 % stratified-bootstrap confidence interval; each ordered pair of methods
the probability of improvement P(X > Y) with its CI; and each method a performance
profile (the fraction of runs scoring above τ). The normalised score is
(return − standing still) / (reference controller − standing still) where a family has
both references, else the raw return (docs/results.md, "Statistics").

rliable draws its bootstrap indices from numpy's global generator; `interval_estimates`
seeds it (BOOTSTRAP_SEED) and restores it afterwards, so the numbers are reproducible and
nothing else's random stream moves.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import numpy as np

BOOTSTRAP_SEED = 0
BOOTSTRAP_REPS = 2000  # bootstrap replications of every CI (rliable's default is 50 000)
CI = 0.95
STILL = "standing still"  # the references bench/reference_policies.py writes
PROFILE_POINTS = 21  # τ values of a performance profile


def normaliser(refs: Mapping[str, float]) -> tuple[float, float] | None:
    """(standing still, reference controller) of a family's references, or None when it
    lacks either (its scores then stay raw returns)."""
    if STILL not in refs:
        return None
    others = [v for k, v in refs.items() if k != STILL and "controller" in k.lower()]
    if len(others) != 1 or others[0] == refs[STILL]:
        return None
    return float(refs[STILL]), float(others[0])


def normalise(values: np.ndarray, norm: tuple[float, float] | None) -> np.ndarray:
    if norm is None:
        return np.asarray(values, dtype=float)
    low, high = norm
    return (np.asarray(values, dtype=float) - low) / (high - low)


@contextmanager
def seeded_global_rng(seed: int) -> Iterator[None]:
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def iqm(scores: np.ndarray) -> float:
    """The interquartile mean of a [runs, tasks] matrix (rliable.metrics.aggregate_iqm)."""
    from rliable import metrics

    return float(metrics.aggregate_iqm(scores))


def interval_estimates(
    scores: Mapping[str, np.ndarray], reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED
) -> dict[str, dict[str, float]]:
    """Per method (scores: [runs] or [runs, tasks]): IQM and its 95 % stratified-bootstrap
    CI; `ci_low`/`ci_high` are NaN for a method with fewer than two runs (no interval)."""
    from rliable import library, metrics

    out: dict[str, dict[str, float]] = {}
    for method, raw in scores.items():
        x = _matrix(raw)
        row = {"iqm": iqm(x), "runs": float(x.shape[0]), "ci_low": np.nan, "ci_high": np.nan}
        if x.shape[0] > 1:
            with seeded_global_rng(seed):
                _, ci = library.get_interval_estimates(
                    {method: x},
                    lambda s: np.array([metrics.aggregate_iqm(s)]),
                    reps=reps,
                    confidence_interval_size=CI,
                )
            row["ci_low"], row["ci_high"] = float(ci[method][0, 0]), float(ci[method][1, 0])
        out[method] = row
    return out


def improvement_probabilities(
    scores: Mapping[str, np.ndarray], reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED
) -> list[dict[str, Any]]:
    """P(X > Y) for each ordered pair of methods, with its 95 % CI (NaN with one run).

    Each unordered pair is bootstrapped once: P(Y > X) = 1 − P(X > Y) exactly (ties count
    one half), so the reversed pair's CI is the mirror of the same bootstrap distribution.
    """
    from rliable import library, metrics

    out = []
    names = sorted(scores)
    for i, x_name in enumerate(names):
        for y_name in names[i + 1 :]:
            x, y = _matrix(scores[x_name]), _matrix(scores[y_name])
            point = float(metrics.probability_of_improvement(x, y))
            low = high = np.nan
            if min(x.shape[0], y.shape[0]) > 1:
                with seeded_global_rng(seed):
                    _, ci = library.get_interval_estimates(
                        {"pair": [x, y]},
                        lambda a, b: np.array([metrics.probability_of_improvement(a, b)]),
                        reps=reps,
                        confidence_interval_size=CI,
                    )
                low, high = float(ci["pair"][0, 0]), float(ci["pair"][1, 0])
            out.append({"x": x_name, "y": y_name, "p": point, "ci_low": low, "ci_high": high})
            out.append(
                {
                    "x": y_name,
                    "y": x_name,
                    "p": 1.0 - point,
                    "ci_low": 1.0 - high,
                    "ci_high": 1.0 - low,
                }
            )
    return out


def performance_profiles(
    scores: Mapping[str, np.ndarray], reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED
) -> dict[str, Any]:
    """τ values over the scores' range and, per method, the fraction of runs above each τ
    with its CI band (rliable.library.create_performance_profile)."""
    from rliable import library

    every = np.concatenate([_matrix(v).ravel() for v in scores.values()])
    lo, hi = float(every.min()), float(every.max())
    taus = np.linspace(lo - 1e-9, hi + 1e-9, PROFILE_POINTS)
    with seeded_global_rng(seed):
        profile, band = library.create_performance_profile(
            {m: _matrix(v) for m, v in scores.items()}, taus, reps=reps
        )
    return {
        "tau": taus.tolist(),
        "methods": {
            m: {
                "fraction": np.asarray(profile[m]).tolist(),
                "ci_low": np.asarray(band[m][0]).tolist(),
                "ci_high": np.asarray(band[m][1]).tolist(),
            }
            for m in profile
        },
    }


def _matrix(values: Any) -> np.ndarray:
    x = np.asarray(values, dtype=float)
    return x[:, None] if x.ndim == 1 else x


SCORED = ("auc", "last")  # the comparison's primary score, then the last evaluations
SCORE_TITLES = {"auc": "AUC", "last": "mean of the last 3 evaluations"}


def family_statistics(
    scores: Mapping[str, Mapping[str, list[float]]],
    refs: Mapping[str, float],
    reps: int = BOOTSTRAP_REPS,
) -> dict[str, Any]:
    """`scores[method][score]` over seeds → per score: each method's IQM and CI, the
    pairwise probabilities of improvement and the performance profiles, all of normalised
    scores (`normalised` says whether the family's references allowed it)."""
    norm = normaliser(refs)
    out: dict[str, Any] = {"normalised": norm is not None, "normaliser": norm, "scores": {}}
    for score in SCORED:
        per = {m: normalise(np.asarray(v[score]), norm) for m, v in scores.items() if v.get(score)}
        if not per:
            continue
        out["scores"][score] = {
            "iqm": interval_estimates(per, reps),
            "improvement": improvement_probabilities(per, reps) if len(per) > 1 else [],
            "profiles": performance_profiles(per, reps),
        }
    return out


def _ci(row: Mapping[str, float], digits: int = 3) -> str:
    if np.isnan(row["ci_low"]):
        return "(one seed: no CI)"
    return f"[{row['ci_low']:.{digits}f}, {row['ci_high']:.{digits}f}]"


def statistics_markdown(stats: Mapping[str, Mapping[str, Any]], reps: int) -> str:
    """summary.md's statistics section: per family, the IQM table and the probabilities of
    improvement, for each score."""
    lines = [
        f"## Statistics (rliable: IQM and 95 % stratified-bootstrap CIs over seeds, {reps} "
        "replications)",
        "",
        f"Bootstrap seed {BOOTSTRAP_SEED}. Normalised score = "
        "(return − standing still) / (reference controller − standing still) where the "
        "family has both references (SWEEP/references.json), else the raw return.",
    ]
    for env, fam in stats.items():
        kind = "normalised score" if fam["normalised"] else "raw return (no two references)"
        lines += ["", f"### {env} ({kind})", ""]
        lines += [
            "| method | seeds | "
            + " | ".join(f"IQM {SCORE_TITLES[s]} [95 % CI]" for s in fam["scores"])
            + " |"
        ]
        lines += ["|---|---|" + "---|" * len(fam["scores"])]
        methods = sorted(next(iter(fam["scores"].values()))["iqm"]) if fam["scores"] else []
        for m in methods:
            cells = []
            for s in fam["scores"].values():
                r = s["iqm"].get(m)
                cells.append("" if r is None else f"{r['iqm']:.3f} {_ci(r)}")
            runs = int(next(iter(fam["scores"].values()))["iqm"][m]["runs"])
            lines.append(f"| {m} | {runs} | " + " | ".join(cells) + " |")
        for score, s in fam["scores"].items():
            if not s["improvement"]:
                continue
            lines += ["", f"P(row > column), {SCORE_TITLES[score]} [95 % CI]:", ""]
            lines += ["| X \\ Y | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
            table = {(p["x"], p["y"]): p for p in s["improvement"]}
            for x in methods:
                cells = []
                for y in methods:
                    p = table.get((x, y))
                    cells.append("—" if p is None else f"{p['p']:.2f} {_ci(p, 2)}")
                lines.append(f"| {x} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
