"""Learning curves as PNG, drawn from progress.csv files only (so any run can be re-plotted)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from drat_cli.logging import read_progress


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_run(run_dir: str | Path) -> list[Path]:
    """plots/returns.png (test and train return vs env steps) and plots/losses.png."""
    run_dir = Path(run_dir)
    rows = read_progress(run_dir / "progress.csv")
    if not rows:
        return []
    plt = _pyplot()
    out_dir = run_dir / "plots"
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
    return written


def declared_diagnostics(run_dir: Path) -> dict[str, str]:
    """The diagnostics a run's components declare worth plotting (key -> title): the
    transfer component's, then its value target's (read from the run's config.yaml; a
    target that cannot be loaded declares nothing)."""
    import yaml

    from drat_cli import registry
    from drat_cli.transfer.component import PLOTS

    out = dict(PLOTS)
    path = Path(run_dir) / "config.yaml"
    try:
        name = yaml.safe_load(path.read_text())["target"]["name"]
        target = registry.load("targets", name)
    except (OSError, KeyError, TypeError, yaml.YAMLError, registry.PluginError):
        return out
    for key, title in getattr(target, "plots", {}).items():
        out[f"target/{key}"] = title
    return out


def sweep_runs(sweep_dir: Path) -> dict[str, dict[str, list[list[dict[str, float]]]]]:
    """env → method → list (over seeds) of progress rows."""
    import json

    spec = json.loads((sweep_dir / "sweep.json").read_text())
    out: dict[str, dict[str, list]] = {}
    for env in spec["envs"]:
        for method in spec["methods"]:
            seeds = spec["seeds"]  # a list, or a count N (sweeps before --seeds took lists)
            for seed in range(seeds) if isinstance(seeds, int) else seeds:
                path = sweep_dir / env / method / f"seed{seed}" / "progress.csv"
                if path.is_file():
                    rows = read_progress(path)
                    if rows:
                        out.setdefault(env, {}).setdefault(method, []).append(rows)
    return out


def curve(runs: list[list[dict[str, float]]], key: str):
    """Mean and std over seeds of `key` against mean env steps, at iterations all seeds have."""
    import numpy as np

    n = min(len(r) for r in runs)
    steps = np.array([[r[i]["env_steps"] for i in range(n)] for r in runs]).mean(0)
    vals = np.array([[r[i].get(key, math.nan) for i in range(n)] for r in runs])
    keep = ~np.isnan(vals).any(0)
    return steps[keep], vals[:, keep].mean(0), vals[:, keep].std(0)


LAST_K = 3  # evaluations averaged into the "last" score: one evaluation is noisy


def run_scores(rows: list[dict[str, float]]) -> dict[str, float] | None:
    """One run's test-return scores: first and final evaluation, the mean of the last
    LAST_K evaluations, and the area under the curve over env steps divided by its span
    (the mean return over steps). None for a run that has not evaluated yet."""
    import numpy as np

    pts = [
        (x["env_steps"], x["eval/return_test"])
        for x in rows
        if not math.isnan(x.get("eval/return_test", math.nan))
    ]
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


def summarise(data: dict) -> list[dict]:
    """run_scores per env and method, as mean and std over seeds."""
    import numpy as np

    rows = []
    for env, methods in data.items():
        for method, runs in methods.items():
            scores = [x for x in (run_scores(r) for r in runs) if x is not None]
            if not scores:
                continue
            row: dict = {"env": env, "method": method, "seeds": len(scores)}
            for key in ("first", "final", "last", "auc"):
                vals = [x[key] for x in scores]
                row[f"{key}_mean"] = float(np.mean(vals))
                row[f"{key}_std"] = float(np.std(vals))
            rows.append(row)
    return rows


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


def plot_sweep(sweep_dir: str | Path) -> list[Path]:
    """Per family: test return vs env steps (mean ± std over seeds, a line per method), the
    diagnostics of the paper's Figs. 4–5, and summary.md / summary.json with final and AUC."""
    import json

    sweep_dir = Path(sweep_dir)
    data = sweep_runs(sweep_dir)
    plt = _pyplot()
    out_dir = sweep_dir / "plots"
    out_dir.mkdir(exist_ok=True)
    written = []
    references = read_references(sweep_dir)
    for env, methods in data.items():
        curves = {m: curve(runs, "eval/return_test") for m, runs in sorted(methods.items())}
        curves = {m: c for m, c in curves.items() if len(c[0])}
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
                if key.startswith("diag/value_error"):  # dr's errors dwarf the rest
                    ax.set_yscale("symlog", linthresh=1.0)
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
    rows = summarise(data)
    (sweep_dir / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    lines = [
        "| env | method | seeds | first evaluation | final evaluation "
        f"| mean of the last {LAST_K} | AUC (mean return over steps) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = " | ".join(
            f"{r[k + '_mean']:.3f} ± {r[k + '_std']:.3f}" for k in ("first", "final", "last", "auc")
        )
        lines.append(f"| {r['env']} | {r['method']} | {r['seeds']} | {cells} |")
    (sweep_dir / "summary.md").write_text("\n".join(lines) + "\n")
    written += [sweep_dir / "summary.md", sweep_dir / "summary.json"]
    return written
