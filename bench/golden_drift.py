"""How far each golden smoke run of this checkout is from its recorded fixture.

    .venv/bin/python bench/golden_drift.py [--out bench/results/golden_drift.json]

Runs every fixture of tests/fixtures/golden/ as tests/test_golden.py does (`drat train
--preset smoke --seed 3 run.iterations=3` with the fixture's variant overrides) and
reports, per fixture, the largest relative difference over its recorded float columns
(|got − recorded| / max(|got|, |recorded|), where that is above 1e-6) and the column and
row where it is, and the largest absolute difference of values below 1e-6 (zeros up to
round-off); integer and text columns must be equal. The test passes a fixture up to 1e-3
relative or 1e-6 absolute (tests/conftest.py); this says by how much it does.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_golden import AIR_BEFORE11, ALL, GOLDEN, VARIANTS, split_name, uses_air  # noqa: E402


def read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def drift(got: list[dict[str, str]], want: list[dict[str, str]]) -> dict:
    worst = {"rel": 0.0, "column": None, "row": None, "abs_near_zero": 0.0, "exact_mismatch": []}
    for i, (row, rec) in enumerate(zip(got, want, strict=True)):
        for key, value in rec.items():
            if key.startswith("time/"):
                continue
            mine = row.get(key)
            try:
                a, b = float(mine), float(value)  # type: ignore[arg-type]
            except (TypeError, ValueError):
                if mine != value:
                    worst["exact_mismatch"].append(f"row {i} {key}")
                continue
            if math.isnan(a) and math.isnan(b):
                continue
            scale = max(abs(a), abs(b))
            if scale <= 1e-6:
                worst["abs_near_zero"] = max(worst["abs_near_zero"], abs(a - b))
                continue
            rel = abs(a - b) / scale
            if rel > worst["rel"]:
                worst.update(rel=rel, column=key, row=i)
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=ROOT / "bench" / "results" / "golden_drift.json"
    )
    args = parser.parse_args()
    out = {}
    for name in ALL:
        run_name, _, variant = name.partition(".")
        env, method = split_name(run_name)
        extra = list(VARIANTS[variant]) if variant else []
        if variant == "before11" and uses_air(env, method):
            extra += AIR_BEFORE11
        with tempfile.TemporaryDirectory() as tmp:
            run = Path(tmp) / "run"
            cmd = [sys.executable, "-m", "drat_cli", "train", "--env", env, "--method", method]
            cmd += ["--preset", "smoke", "--seed", "3", "--run-dir", str(run), "--quiet"]
            subprocess.run([*cmd, "run.iterations=3", *extra], check=True, cwd=ROOT)
            got = read(run / "progress.csv")
        out[name] = drift(got, read(GOLDEN / f"{name}.csv"))
        w = out[name]
        print(
            f"{name}: max rel diff {w['rel']:.2e} ({w['column']}, row {w['row']}), "
            f"near zero {w['abs_near_zero']:.1e}",
            flush=True,
        )
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
