"""Learning curves as PNG, drawn from progress.csv files only (so any run can be re-plotted)."""

from __future__ import annotations

import math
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
        pts = [(s, r[key]) for s, r in zip(steps, rows, strict=True)
               if key in r and not math.isnan(r[key])]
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
