"""bench/assemble_sweep.py: finished runs of several sweeps under one sweep.json, nothing
else (an unfinished run would cut its family's curves to its length)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest


def load_script():
    path = Path(__file__).resolve().parents[1] / "bench" / "assemble_sweep.py"
    spec = importlib.util.spec_from_file_location("assemble_sweep", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fake_run(run: Path, iterations: int, done: int, checkpoint: bool = True) -> None:
    run.mkdir(parents=True)
    (run / "config.yaml").write_text(f"run:\n  iterations: {iterations}\n")
    rows = "\n".join(f"{i},{i * 10}" for i in range(done))
    (run / "progress.csv").write_text("iteration,env_steps\n" + rows + ("\n" if done else ""))
    if checkpoint:
        (run / "checkpoints").mkdir()
        (run / "checkpoints" / "latest.pt").write_bytes(b"")


def fake_sweep(root: Path, methods: list[str], seeds: list[int], overrides=()) -> Path:
    root.mkdir(parents=True)
    spec = {"envs": ["fam"], "methods": methods, "seeds": seeds, "preset": "cpu"}
    (root / "sweep.json").write_text(json.dumps({**spec, "overrides": list(overrides)}))
    return root


def test_links_only_finished_runs_and_lists_their_union(tmp_path):
    asm = load_script()
    a = fake_sweep(tmp_path / "a", ["pearl", "air"], [6, 7])
    b = fake_sweep(tmp_path / "b", ["drat"], [6, 7])
    fake_run(a / "fam" / "pearl" / "seed6", 4, 4)
    fake_run(a / "fam" / "pearl" / "seed7", 4, 3)  # still training
    fake_run(a / "fam" / "air" / "seed6", 4, 4, checkpoint=False)  # no checkpoint
    fake_run(b / "fam" / "drat" / "seed7", 4, 4)
    out = tmp_path / "all"
    result = asm.assemble(out, [a, b])
    assert result["linked"] == 2
    spec = json.loads((out / "sweep.json").read_text())
    assert (spec["methods"], spec["seeds"]) == (["pearl", "drat"], [6, 7])
    link = out / "fam" / "drat" / "seed7"
    assert link.is_symlink() and not Path(link.readlink()).is_absolute()
    assert link.resolve() == (b / "fam" / "drat" / "seed7").resolve()
    assert not (out / "fam" / "pearl" / "seed7").exists()
    assert asm.assemble(out, [a, b])["linked"] == 2  # again: the same links, no error


def test_refuses_sweeps_of_different_overrides(tmp_path):
    asm = load_script()
    a = fake_sweep(tmp_path / "a", ["air"], [0], overrides=["env.log_scale_limit=0"])
    b = fake_sweep(tmp_path / "b", ["drat"], [0])
    with pytest.raises(SystemExit, match="differ in overrides"):
        asm.assemble(tmp_path / "all", [a, b])
    assert not (tmp_path / "all").exists()
