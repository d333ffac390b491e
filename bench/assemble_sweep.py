"""One sweep folder from several: the finished runs of each, linked, under one sweep.json.

    .venv/bin/python bench/assemble_sweep.py OUT SWEEP [SWEEP ...]

Two `drat sweep` processes can only share a folder when they ask for the same methods, so
a comparison run as two sweeps side by side (say `pearl`, `air` and `drat-paper` in one,
`drat` in another) is put back together here for `drat plot OUT` and
bench/diagnostics_table.py. Only finished runs are linked (a checkpoint and as many
progress rows as the sweep's preset asks): a run still training would cut every curve of
its family to its length and score its unfinished AUC. The sources must agree on the
preset and the overrides; OUT/sweep.json lists the union of their envs, methods and seeds.
Links are relative, so OUT moves with its sources.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from drat_cli.scores import planned_iterations
from drat_cli.sweep import seed_list
from drat_cli.sweep_run import iterations_done


def finished(run_dir: Path) -> bool:
    total = planned_iterations(run_dir)
    has_checkpoint = (run_dir / "checkpoints" / "latest.pt").is_file()
    return total is not None and has_checkpoint and iterations_done(run_dir) >= total


def assemble(out: Path, sources: list[Path]) -> dict:
    specs = [json.loads((s / "sweep.json").read_text()) for s in sources]
    for key in ("preset", "overrides"):
        values = {json.dumps(sp.get(key)) for sp in specs}
        if len(values) > 1:
            raise SystemExit(f"the sweeps differ in {key}: {sorted(values)}; nothing written.")
    envs: list[str] = []
    methods: list[str] = []
    seeds: set[int] = set()
    out.mkdir(parents=True, exist_ok=True)
    linked = 0
    for src, spec in zip(sources, specs, strict=True):
        for env in spec["envs"]:
            for method in spec["methods"]:
                for seed in seed_list(spec["seeds"]):
                    run = src / env / method / f"seed{seed}"
                    if not finished(run):
                        continue
                    link = out / env / method / f"seed{seed}"
                    if link.exists() or link.is_symlink():
                        if link.resolve() != run.resolve():
                            raise SystemExit(f"{link} already links {link.resolve()}, not {run}.")
                    else:
                        link.parent.mkdir(parents=True, exist_ok=True)
                        link.symlink_to(os.path.relpath(run.resolve(), link.parent.resolve()))
                    linked += 1
                    envs += [env] if env not in envs else []
                    methods += [method] if method not in methods else []
                    seeds.add(seed)
    spec_out = {
        "envs": envs,
        "methods": methods,
        "seeds": sorted(seeds),
        "preset": specs[0].get("preset"),
        "overrides": specs[0].get("overrides", []),
        "assembled_from": [str(s) for s in sources],
    }
    (out / "sweep.json").write_text(json.dumps(spec_out, indent=2) + "\n")
    return {"linked": linked, **spec_out}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("sources", type=Path, nargs="+")
    args = parser.parse_args()
    missing = [str(s) for s in args.sources if not (s / "sweep.json").is_file()]
    if missing:
        sys.exit(f"not a drat sweep folder (no sweep.json): {', '.join(missing)}")
    result = assemble(args.out, args.sources)
    print(f"linked {result['linked']} finished runs into {args.out}: {json.dumps(result)}")


if __name__ == "__main__":
    main()
