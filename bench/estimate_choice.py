"""The choice of `--method drat`'s value target from `drat estimate` runs, and its report.

    .venv/bin/python bench/estimate_choice.py [--root docs/results/estimate]

Reads ROOT/sparse-m3-eta0.1-s{0..5}/estimate.json (the learned ensemble) and
ROOT/sparse-m3-eta0.1-oracle-s{3..5}/estimate.json (the oracle model), all on
point-robot-goal-params-sparse at mismatch 3 and critic noise η = 0.1. Seeds 0–2 choose
(the target with the lowest mean RMSE / spread); seeds 3–5, never used for the choice,
report it. Writes ROOT/choice.json, ROOT/choice.md and ROOT/choice.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

CHOOSE, REPORT = (0, 1, 2), (3, 4, 5)


def rel_rmse(root: Path, tag: str, seeds: tuple[int, ...]) -> dict[str, list[float]]:
    """target → RMSE / spread per seed (seeds whose run is missing are left out)."""
    out: dict[str, list[float]] = {}
    for s in seeds:
        path = root / f"sparse-m3-eta0.1{tag}-s{s}" / "estimate.json"
        if not path.is_file():
            continue
        for level in json.loads(path.read_text())["levels"]:
            for r in level["results"]:
                out.setdefault(r["target"], []).append(float(r["rel_rmse"]))
    return out


def stats(values: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    return {
        t: {"mean": float(np.mean(v)), "std": float(np.std(v)), "seeds": len(v)}
        for t, v in values.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("docs/results/estimate"))
    root = parser.parse_args().root
    chose = stats(rel_rmse(root, "", CHOOSE))
    report = stats(rel_rmse(root, "", REPORT))
    oracle = stats(rel_rmse(root, "-oracle", REPORT))
    winner = min(chose, key=lambda t: chose[t]["mean"])
    out = {
        "family": "point-robot-goal-params-sparse",
        "setting": {"mismatch": 3, "eta": 0.1},
        "choose_seeds": list(CHOOSE),
        "report_seeds": list(REPORT),
        "chosen": winner,
        "choose": chose,
        "report": report,
        "report_oracle": oracle,
    }
    (root / "choice.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = [
        "| target | seeds 0–2 (choose) | seeds 3–5 (report) | seeds 3–5, oracle model |",
        "|---|---:|---:|---:|",
    ]

    def cell(d: dict[str, dict[str, float]], t: str) -> str:
        return f"{d[t]['mean']:.3f} ± {d[t]['std']:.3f}" if t in d else "—"

    for t in sorted(chose, key=lambda t: chose[t]["mean"]):
        mark = " (chosen)" if t == winner else ""
        lines.append(f"| {t}{mark} | {cell(chose, t)} | {cell(report, t)} | {cell(oracle, t)} |")
    (root / "choice.md").write_text(
        "RMSE / spread of the critic targets of transferred rows (mean ± std over seeds), "
        "point-robot-goal-params-sparse, mismatch 3, η = 0.1.\n\n" + "\n".join(lines) + "\n"
    )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = sorted(chose, key=lambda t: chose[t]["mean"])
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(order) + 1.5))
    y = np.arange(len(order))
    for off, (label, d) in zip(
        (-0.25, 0.0, 0.25),
        (("seeds 0–2", chose), ("seeds 3–5", report), ("seeds 3–5, oracle", oracle)),
        strict=True,
    ):
        m = [d.get(t, {"mean": np.nan})["mean"] for t in order]
        s = [d.get(t, {"std": 0.0})["std"] for t in order]
        ax.errorbar(m, y + off, xerr=s, fmt="o", ms=4, label=label)
    ax.set_yticks(y, order)
    ax.set_xscale("log")
    ax.set_xlabel("RMSE / spread of the truth (log scale)")
    ax.set_title("targets vs the truth: sparse family, mismatch 3, η = 0.1", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(root / "choice.png", dpi=110)
    print(f"chosen: {winner}; wrote {root}/choice.json, choice.md, choice.png")


if __name__ == "__main__":
    main()
