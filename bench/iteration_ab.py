"""A `cpu`-preset training iteration of this checkout against an older checkout, alternating.

    git worktree add /tmp/base REV
    ln -s /tmp/base/registry /tmp/base/src/drat_cli/registry_yaml   # see below
    .venv/bin/python bench/iteration_ab.py /tmp/base/src [--env ENV] [--methods pearl air drat]

For each method, two worker processes build the same run (`--preset cpu`, seed 0), one
importing this checkout's `drat_cli`, the other the baseline's (`PYTHONPATH=BASELINE_SRC`,
the same interpreter and packages), and each does its initial collection and one
iteration. Then the script asks them for one iteration at a time, alternating which goes
first, so that both meet the same machine noise, and prints seconds per iteration (median
over rounds, wall clock and the worker's CPU time) and the median per-round old/new ratio.
An iteration is everything the method does: collection, the transfer component, the
gradient steps, ρ_l.

The link: the editable install maps the package `drat_cli.registry_yaml` to this
checkout's registry/, so without one of its own the baseline would read this checkout's
YAML, whose keys it may not know.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

WORKER = r"""
import json, sys, time
import torch
import os
import drat_cli
from drat_cli.perf import tune_allocator
if os.path.exists(os.path.join(os.path.dirname(drat_cli.__file__), "compose.py")):
    from drat_cli.compose import compose
    from drat_cli.methods import method_plugins
    from drat_cli.components import build
else:  # a checkout from before config.py was split (issue 28), such as f42454a
    from drat_cli.config import compose, method_plugins
    from drat_cli.train import build
env, method, threads = sys.argv[1], sys.argv[2], int(sys.argv[3])
tune_allocator()
torch.set_num_threads(threads)
rel, tgt = method_plugins(method, env)
cfg = compose(env, "pearl", rel, tgt, preset="cpu", overrides=["run.seed=0"])
base = build(cfg).base
base.initial_collection()
base.train_iteration(0)
print(json.dumps({"ready": True}), flush=True)
it = 1
for line in sys.stdin:
    w0, c0 = time.perf_counter(), time.process_time()
    base.train_iteration(it)
    it += 1
    print(json.dumps({"wall": time.perf_counter() - w0, "cpu": time.process_time() - c0}),
          flush=True)
"""


def start(src: Path | None, env: str, method: str, threads: int) -> subprocess.Popen:
    environ = dict(os.environ)
    if src is not None:
        if not (src / "drat_cli" / "registry_yaml").exists():
            sys.exit(f"{src}/drat_cli/registry_yaml is missing: link the baseline's registry/")
        environ["PYTHONPATH"] = str(src)
    proc = subprocess.Popen(
        [sys.executable, "-c", WORKER, env, method, str(threads)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=environ,
    )
    return proc


def ask(proc: subprocess.Popen) -> dict:
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write("go\n")
    proc.stdin.flush()
    return json.loads(proc.stdout.readline())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("baseline_src", type=Path, help="the baseline checkout's src/ folder")
    parser.add_argument("--env", default="point-robot-goal-params-sparse")
    parser.add_argument("--methods", nargs="*", default=["pearl", "air", "drat"])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    out = {}
    for method in args.methods:
        procs = {
            "old": start(args.baseline_src.resolve(), args.env, method, args.threads),
            "new": start(None, args.env, method, args.threads),
        }
        for proc in procs.values():  # both built and warm before any timing
            assert proc.stdout is not None
            json.loads(proc.stdout.readline())
        times: dict[str, list[dict]] = {"old": [], "new": []}
        for r in range(args.rounds):
            for name in ("old", "new") if r % 2 == 0 else ("new", "old"):
                times[name].append(ask(procs[name]))
        for proc in procs.values():
            assert proc.stdin is not None
            proc.stdin.close()
            proc.wait()
        res = {}
        for key in ("wall", "cpu"):
            o = np.array([t[key] for t in times["old"]])
            n = np.array([t[key] for t in times["new"]])
            res[key] = {
                "old_s": float(np.median(o)),
                "new_s": float(np.median(n)),
                "speedup": float(np.median(o / n)),
            }
        out[method] = res
        print(
            f"{args.env} {method} ({args.threads} thread{'s' * (args.threads > 1)}): "
            f"s per iteration, wall old {res['wall']['old_s']:.2f} new {res['wall']['new_s']:.2f} "
            f"(speed-up {res['wall']['speedup']:.2f}), CPU old {res['cpu']['old_s']:.2f} "
            f"new {res['cpu']['new_s']:.2f} (speed-up {res['cpu']['speedup']:.2f})",
            flush=True,
        )


if __name__ == "__main__":
    main()
