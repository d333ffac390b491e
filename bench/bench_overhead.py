"""DRaT's cost over AIR: seconds per training iteration, alternating, same settings.

.venv/bin/python bench/bench_overhead.py [--quick]   →  bench/results/overhead.json

`air` and `drat` at the `cpu` preset (its gradient steps, its transfer budget), one torch
thread as a sweep's run has, medians of 5 alternating rounds; target ≤ 1.15
(docs/benchmarks.md, "DRaT's cost over AIR").
"""

import json
import sys
from pathlib import Path

from drat_cli.bench import run_overhead_bench

if __name__ == "__main__":
    result = run_overhead_bench(Path(__file__).parent / "results", quick="--quick" in sys.argv)
    print(
        json.dumps(
            {
                env: {k: v for k, v in r.items() if k != "per_round"}
                for env, r in result["envs"].items()
            },
            indent=2,
        )
    )
