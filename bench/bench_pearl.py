"""PEARL throughput: gradient steps/s vs. the GEMM rate, env steps/s in collection.

.venv/bin/python bench/bench_pearl.py [--quick]   →  bench/results/pearl.json
"""

import json
import sys
from pathlib import Path

from drat_cli.bench import run_pearl_bench

if __name__ == "__main__":
    result = run_pearl_bench(Path(__file__).parent / "results", quick="--quick" in sys.argv)
    print(
        json.dumps(
            {k: {kk: vv for kk, vv in v.items() if kk != "per_round"} for k, v in result.items()},
            indent=2,
        )
    )
