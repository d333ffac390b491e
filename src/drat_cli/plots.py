"""Learning curves as PNG, drawn from progress.csv files only (so any run can be re-plotted).

The drawing only: a run's and a sweep's scores and the summary tables a sweep's plots are
written with are `drat_cli.scores`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

from drat_cli import manifest
from drat_cli import stats as rl_stats
from drat_cli.logging import read_progress
from drat_cli.scores import (
    PRE_RETURN_KEY,
    RETURN_KEY,
    read_references,
    summary_tables,
    sweep_runs,
    write_summary,
)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# DRaE's w_d distribution over the valid transferred steps (targets/drae.py): quantiles
# and the fractions at w_d's clips; key -> the quantile's level (or the line's label)
W_D_QUANTILES = {f"target/w_d_q{q:02d}": q for q in (5, 25, 50, 75, 95)}
W_D_CLIPS = {
    "target/w_d_frac_clipped_low": "at the lower clip ρ_l",
    "target/w_d_frac_clipped_high": "at the upper clip ρ_max",
}


def seed_means(
    runs: list[list[dict[str, float]]], keys: Sequence[str]
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Mean over seeds of each of `keys` against mean env steps, at the iterations all seeds
    have and where every key is finite in every seed (one mask for all keys, so the arrays
    line up: a quantile band is never drawn from different iterations per edge)."""
    import numpy as np

    n = min(len(r) for r in runs)
    steps = np.array([[r[i]["env_steps"] for i in range(n)] for r in runs]).mean(0)
    vals = {k: np.array([[r[i].get(k, math.nan) for i in range(n)] for r in runs]) for k in keys}
    keep = np.ones(n, dtype=bool)
    for v in vals.values():
        keep &= np.isfinite(v).all(0)
    return steps[keep], {k: v[:, keep].mean(0) for k, v in vals.items()}


def w_d_curves(runs: list[list[dict[str, float]]]) -> dict[str, Any] | None:
    """What the w_d figure draws for one method: the seed means of the quantiles
    (`quantiles`: level -> array, against `x`) and of the clip fractions the target logs
    (`clips`: key -> array, against `x_clips`). None when the runs log no w_d quantiles."""
    if not runs or not all(k in runs[0][0] for k in W_D_QUANTILES):
        return None
    x, q = seed_means(runs, list(W_D_QUANTILES))
    clip_keys = [k for k in W_D_CLIPS if k in runs[0][0]]
    x_clips, clips = seed_means(runs, clip_keys) if clip_keys else (x[:0], {})
    return {
        "x": x,
        "quantiles": {W_D_QUANTILES[k]: v for k, v in q.items()},
        "x_clips": x_clips,
        "clips": clips,
        "seeds": len(runs),
    }


def _few_ticks() -> Any:
    from matplotlib.ticker import MaxNLocator

    return MaxNLocator(nbins=4)


def _draw_w_d(ax_q: Any, ax_c: Any, c: dict[str, Any], title: str) -> None:
    q = c["quantiles"]
    ax_q.fill_between(c["x"], q[5], q[95], color="C0", alpha=0.15, lw=0, label="5–95 %")
    ax_q.fill_between(c["x"], q[25], q[75], color="C0", alpha=0.35, lw=0, label="25–75 %")
    ax_q.plot(c["x"], q[50], color="C0", lw=1.5, label="median")
    ax_q.set_title(title, fontsize=9)
    ax_q.set_ylabel("w_d")
    ax_q.grid(alpha=0.3)
    ax_q.legend(fontsize=7)
    for i, (key, values) in enumerate(c["clips"].items()):
        ax_c.plot(c["x_clips"], values, color=f"C{i + 1}", lw=0.8, label=W_D_CLIPS[key])
    ax_c.set_ylabel("fraction of steps")
    ax_c.set_xlabel("environment steps")
    ax_c.xaxis.set_major_locator(_few_ticks())  # narrow panels: long step counts overlap
    ax_c.set_ylim(-0.02, 1.02)
    ax_c.grid(alpha=0.3)
    if c["clips"]:
        ax_c.legend(fontsize=7)


def plot_w_d(curves: dict[str, dict[str, Any] | None], title: str, path: Path) -> Path | None:
    """One column per method (name -> `w_d_curves`): the quantile bands above, the clip
    fractions below. Nothing is written when no method logs w_d quantiles."""
    shown = {m: c for m, c in curves.items() if c is not None and len(c["x"])}
    if not shown:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(
        2,
        len(shown),
        figsize=(4.2 * len(shown), 5.0),
        sharex="col",
        squeeze=False,
        gridspec_kw={"height_ratios": [2, 1]},
    )
    for col, (method, c) in enumerate(sorted(shown.items())):
        seeds = f" ({c['seeds']} seeds)" if c["seeds"] > 1 else ""
        _draw_w_d(axes[0, col], axes[1, col], c, f"{title}: {method}{seeds}" if method else title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


RUN_PLOTS = ("returns.png", "losses.png", "w_d.png")  # what plot_run may draw into plots/


def plot_run(run_dir: str | Path) -> list[Path]:
    """plots/returns.png (test and train return vs env steps), plots/losses.png and, for a
    target that logs them, plots/w_d.png (the w_d quantiles and clip fractions)."""
    run_dir = Path(run_dir)
    rows = read_progress(run_dir / "progress.csv")
    if not rows:
        return []
    plt = _pyplot()
    out_dir = run_dir / "plots"
    manifest.record_if_run(run_dir, *(out_dir / name for name in RUN_PLOTS))
    out_dir.mkdir(exist_ok=True)
    steps = [r["env_steps"] for r in rows]
    written = []

    fig, ax = plt.subplots(figsize=(6, 4))
    for split in ("test", "train"):
        key = f"eval/return_{split}"
        pts = [
            (s, r[key])
            for s, r in zip(steps, rows, strict=True)
            if key in r and not math.isnan(r[key])
        ]
        if pts:
            ax.plot(*zip(*pts, strict=True), marker="o", ms=3, label=f"{split} tasks")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("return (last trajectory)")
    ax.set_title(run_dir.name)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = out_dir / "returns.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    loss_keys = [k for k in rows[0] if k.startswith("loss/")]
    if loss_keys:
        fig, axes = plt.subplots(1, len(loss_keys), figsize=(3.2 * len(loss_keys), 3))
        axes = axes if len(loss_keys) > 1 else [axes]
        for ax, key in zip(axes, loss_keys, strict=True):
            ax.plot(steps, [r[key] for r in rows])
            ax.set_title(key)
            ax.set_xlabel("env steps")
            ax.grid(alpha=0.3)
        fig.tight_layout()
        path = out_dir / "losses.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    w_d = plot_w_d({"": w_d_curves([rows])}, run_dir.name, out_dir / "w_d.png")
    if w_d is not None:
        written.append(w_d)
    return written


def declared_diagnostics(run_dir: Path) -> dict[str, str]:
    """The diagnostics a run's components declare worth plotting (key -> title): the
    transfer component's, then its value target's (read from the run's config.yaml; a
    target that cannot be loaded declares nothing)."""
    import yaml

    from drat_cli import discovery
    from drat_cli.transfer.component import PLOTS

    out = dict(PLOTS)
    path = Path(run_dir) / "config.yaml"
    try:
        name = yaml.safe_load(path.read_text())["target"]["name"]
        target = discovery.load("targets", name)
    except (OSError, KeyError, TypeError, yaml.YAMLError, discovery.PluginError):
        return out
    for key, title in getattr(target, "plots", {}).items():
        out[f"target/{key}"] = title
    return out


def curve(runs: list[list[dict[str, float]]], key: str):
    """Mean and std over seeds of `key` against mean env steps, at iterations all seeds have."""
    import numpy as np

    n = min(len(r) for r in runs)
    steps = np.array([[r[i]["env_steps"] for i in range(n)] for r in runs]).mean(0)
    vals = np.array([[r[i].get(key, math.nan) for i in range(n)] for r in runs])
    keep = ~np.isnan(vals).any(0)
    return steps[keep], vals[:, keep].mean(0), vals[:, keep].std(0)


def off_scale(means: dict[str, Sequence[float]], factor: float = 10.0) -> list[str]:
    """Methods whose median curve value is more than `factor` spreads from the others'
    median. Spread: the median absolute deviation of the methods' medians, but at least
    the typical spread within one curve, so methods that all sit still are never split.
    One diverging method would otherwise flatten every other curve."""
    import numpy as np

    if len(means) < 3:
        return []
    med = {m: float(np.median(v)) for m, v in means.items()}
    centre = float(np.median(list(med.values())))
    spread = float(np.median([abs(v - centre) for v in med.values()]))
    within = float(np.median([np.std(v) for v in means.values()]))
    spread = max(spread, within, 0.01 * abs(centre), 1e-12)
    return sorted(m for m, v in med.items() if abs(v - centre) > factor * spread)


def plot_sweep(
    sweep_dir: str | Path,
    reps: int = rl_stats.BOOTSTRAP_REPS,
    left_out: list[str] | None = None,
) -> list[Path]:
    """Per family: test return vs env steps (mean ± std over seeds, a line per method;
    dashed, the pre-update return of the methods that adapt at evaluation), the
    diagnostics of the paper's Figs. 4–5, the w_d distribution of the methods that log it
    (<env>-w_d.png), and summary.md / summary.json with final and AUC (drat_cli.scores)."""
    sweep_dir = Path(sweep_dir)
    left_out = [] if left_out is None else left_out  # unfinished runs, listed in summary.md
    data = sweep_runs(sweep_dir, left_out)
    plt = _pyplot()
    out_dir = sweep_dir / "plots"
    out_dir.mkdir(exist_ok=True)
    written = []
    references = read_references(sweep_dir)
    for env, methods in data.items():
        curves = {m: curve(runs, RETURN_KEY) for m, runs in sorted(methods.items())}
        curves = {m: c for m, c in curves.items() if len(c[0])}
        pre_curves = {
            m: curve(runs, PRE_RETURN_KEY)
            for m, runs in methods.items()
            if m in curves and PRE_RETURN_KEY in runs[0][0]
        }
        far = off_scale({m: c[1] for m, c in curves.items()})
        colour = {m: f"C{i % 10}" for i, m in enumerate(sorted(curves))}  # same in each panel
        panels = [(sorted(curves), "all methods")]
        if far:
            panels.append(
                ([m for m in sorted(curves) if m not in far], "without " + ", ".join(far))
            )
        fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.2))
        axes = axes if len(panels) > 1 else [axes]
        for ax, (shown, title) in zip(axes, panels, strict=True):
            for method in shown:
                x, m, s = curves[method]
                ax.plot(x, m, color=colour[method], label=f"{method} ({len(methods[method])})")
                ax.fill_between(x, m - s, m + s, color=colour[method], alpha=0.2)
                if method in pre_curves and len(pre_curves[method][0]):
                    px, pm, _ = pre_curves[method]
                    ax.plot(
                        px, pm, color=colour[method], ls="--", lw=1, label=f"{method}, pre-update"
                    )
            for k, (label, value) in enumerate(sorted(references.get(env, {}).items())):
                ax.axhline(value, color="0.3", ls=("--", ":", "-.")[k % 3], lw=1, label=label)
            ax.set_xlabel("environment steps")
            ax.set_ylabel("test return (last trajectory)")
            ax.set_title(f"{env}: {title}" if far else env, fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / f"{env}-returns.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
        declared: dict[str, str] = {}
        for method in sorted(methods):
            run_dir = next((sweep_dir / env / method).glob("seed*"), None)
            if run_dir is not None:
                declared.update(declared_diagnostics(run_dir))
        present = [
            (k, t) for k, t in declared.items() if any(k in runs[0][0] for runs in methods.values())
        ]
        if present:
            fig, axes = plt.subplots(1, len(present), figsize=(3.6 * len(present), 3.2))
            axes = axes if len(present) > 1 else [axes]
            for ax, (key, title) in zip(axes, present, strict=True):
                for method, runs in sorted(methods.items()):
                    if key in runs[0][0]:
                        x, m, s = curve(runs, key)
                        if len(x):
                            c = colour.get(method)
                            ax.plot(x, m, color=c, label=method)
                            ax.fill_between(x, m - s, m + s, color=c, alpha=0.2)
                if key.startswith("diag/value_"):  # dr's errors dwarf the rest
                    ax.set_yscale("symlog", linthresh=1.0)
                if key.startswith("diag/value_error"):
                    ax.set_ylim(bottom=0.0)  # errors are magnitudes; mean − std can dip below
                ax.set_title(title, fontsize=9)
                ax.set_xlabel("env steps")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=7)
            fig.tight_layout()
            path = out_dir / f"{env}-diagnostics.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(path)
        w_d = {m: w_d_curves(runs) for m, runs in methods.items()}
        w_d_path = plot_w_d(w_d, env, out_dir / f"{env}-w_d.png")
        if w_d_path is not None:
            written.append(w_d_path)
    rows, stats = summary_tables(data, references, reps)
    for env, fam in stats.items():
        drawn = plot_statistics(fam, env, out_dir / f"{env}-statistics.png")
        if drawn is not None:
            written.append(drawn)
    written += write_summary(sweep_dir, rows, stats, reps, left_out)
    return written


def plot_statistics(fam: dict[str, Any], env: str, path: Path) -> Path | None:
    """Per score: each method's IQM with its 95 % CI, and its performance profile."""
    scores = fam["scores"]
    if not scores:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(len(scores), 2, figsize=(10, 3.4 * len(scores)), squeeze=False)
    unit = "normalised score" if fam["normalised"] else "return"
    for row, (score, s) in enumerate(scores.items()):
        methods = sorted(s["iqm"])
        colour = {m: f"C{i % 10}" for i, m in enumerate(methods)}
        ax = axes[row, 0]
        for i, m in enumerate(methods):
            r = s["iqm"][m]
            ax.plot([r["iqm"]], [i], "o", color=colour[m])
            if not math.isnan(r["ci_low"]):
                ax.hlines(i, r["ci_low"], r["ci_high"], color=colour[m], lw=4, alpha=0.5)
        ax.set_yticks(range(len(methods)), [f"{m} ({int(s['iqm'][m]['runs'])})" for m in methods])
        title = rl_stats.SCORE_TITLES[score]
        one = all(math.isnan(s["iqm"][m]["ci_low"]) for m in methods)
        ci = " (one seed: no CI)" if one else ", 95 % CI"
        ax.set_title(f"{env}\nIQM of the {title}{ci}", fontsize=10)
        ax.set_xlabel(unit)
        ax.grid(alpha=0.3)
        ax = axes[row, 1]
        prof = s["profiles"]
        for m in methods:
            p = prof["methods"][m]
            ax.plot(prof["tau"], p["fraction"], color=colour[m], label=m)
            if not one:
                ax.fill_between(prof["tau"], p["ci_low"], p["ci_high"], color=colour[m], alpha=0.2)
        ax.set_title(f"performance profile ({title})", fontsize=10)
        ax.set_xlabel(f"τ ({unit})")
        ax.set_ylabel("fraction of runs > τ")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
