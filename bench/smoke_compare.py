"""Compare the progress.csv files of runs made by two versions of drat, column by column.

    python bench/smoke_compare.py OLD_ROOT NEW_ROOT [--pair NEW_RUN=OLD_RUN ...] [--json OUT]

Each root holds one run directory per run (`ROOT/NAME/progress.csv`); runs of the same NAME
under both roots are compared, and each `--pair NEW_RUN=OLD_RUN` compares a run of the new
root with one of another name under the old root (a run with overrides that restore the
old behaviour). Timing columns (`time/*`) and columns that only one of the two files has
are left out (and listed). A run is `identical` when every other cell is equal (NaN equal
to NaN, an empty cell to an empty cell); else `differs`, with the columns that differ and
the largest relative difference |a − b| / max(|a|, |b|) over their cells.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Any


def read_progress(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def cell_difference(a: str, b: str) -> float:
    """0 for equal cells, the relative difference of two numbers, inf for unequal text."""
    if a == b:
        return 0.0
    x, y = _number(a), _number(b)
    if x is None or y is None:
        return math.inf
    if math.isnan(x) and math.isnan(y):
        return 0.0
    if math.isnan(x) or math.isnan(y):
        return math.inf
    if x == y:
        return 0.0
    return abs(x - y) / max(abs(x), abs(y))


def compare(old: Path, new: Path) -> dict[str, Any]:
    """The comparison of two progress.csv files (see the module docstring)."""
    old_cols, old_rows = read_progress(old)
    new_cols, new_rows = read_progress(new)
    shared = [c for c in new_cols if c in old_cols and not c.startswith("time/")]
    out: dict[str, Any] = {
        "old": str(old),
        "new": str(new),
        "rows": [len(old_rows), len(new_rows)],
        "only_old": [c for c in old_cols if c not in new_cols],
        "only_new": [c for c in new_cols if c not in old_cols],
        "columns": len(shared),
        "differs": {},
    }
    for col in shared:
        worst = max(
            (cell_difference(a[col], b[col]) for a, b in zip(old_rows, new_rows, strict=False)),
            default=0.0,
        )
        if worst > 0:
            out["differs"][col] = worst
    out["identical"] = not out["differs"] and len(old_rows) == len(new_rows)
    return out


def summary_line(name: str, result: dict[str, Any]) -> str:
    if result["identical"]:
        verdict = "identical"
    else:
        cols = result["differs"]
        worst = max(cols.values(), default=0.0)
        rows = "" if result["rows"][0] == result["rows"][1] else f" rows {result['rows']};"
        verdict = f"differs:{rows} {len(cols)} of {result['columns']} columns, max rel {worst:.3g}"
        verdict += f" ({', '.join(sorted(cols))})"
    return f"{name}: {verdict}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("old_root", type=Path)
    parser.add_argument("new_root", type=Path)
    parser.add_argument("--pair", action="append", default=[], metavar="NEW_RUN=OLD_RUN")
    parser.add_argument("--json", type=Path, help="write every comparison here")
    args = parser.parse_args()
    old_runs = {p.parent.name for p in args.old_root.glob("*/progress.csv")}
    new_runs = {p.parent.name for p in args.new_root.glob("*/progress.csv")}
    pairs = [(name, name) for name in sorted(old_runs & new_runs)]
    for text in args.pair:
        new_name, _, old_name = text.partition("=")
        pairs.append((new_name, old_name))
    results = {}
    for new_name, old_name in pairs:
        label = new_name if new_name == old_name else f"{new_name} (against {old_name})"
        results[label] = compare(
            args.old_root / old_name / "progress.csv", args.new_root / new_name / "progress.csv"
        )
        print(summary_line(label, results[label]))
    left_out = sorted({c for r in results.values() for c in r["only_old"] + r["only_new"]})
    if left_out:
        print(f"columns in one version only (not compared): {', '.join(left_out)}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
