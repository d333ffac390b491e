"""`run.device`: resolution, clear refusals, CPU runs unchanged, checkpoints across devices.

The CUDA tests are skipped where torch sees no GPU (this project's CPU build of torch
never does); tests/test_golden.py holds the CPU numbers that `run.device=cpu` must keep for
the pearl base, fixtures/device/ those of the maml and mql bases, and
tests/test_device_meta.py checks on torch's `meta` device that what the components create
follows the device they are given.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from conftest import assert_matches_recorded, progress_numbers

from drat_cli.device import resolve_device, to_device
from drat_cli.perf import cap_xla_threads

RECORDED_DIR = Path(__file__).parent / "fixtures" / "device"
# the maml and mql smoke runs recorded before they took run.device (fixtures/device/README.md)
RECORDED = {
    "point-robot-maml": ("--env", "point-robot", "--method", "maml"),
    "point-robot-maml-trpo": ("--env", "point-robot", "--method", "maml", "base.outer=trpo"),
    "point-robot-maml-drat": ("--env", "point-robot", "--method", "maml-drat"),
    "point-robot-maml-drat-mb": (
        "--env", "point-robot", "--base", "maml", "--relabel", "air", "--target", "drae-mb",
    ),
    "point-robot-params-maml-drat": ("--env", "point-robot-params", "--method", "maml-drat"),
    "point-robot-mql": ("--env", "point-robot", "--method", "mql"),
}  # fmt: skip
RECORDED_FAST = {"point-robot-maml-drat", "point-robot-mql"}
HAVE_CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not HAVE_CUDA, reason="torch sees no CUDA device")
SMOKE = (
    "--env", "point-robot", "--method", "pearl", "--preset", "smoke", "--quiet",
    "run.iterations=2", "base.num_train_steps_per_itr=2",
)  # fmt: skip
# smoke runs of every base; drat and maml-drat fit p_ψ and compute value targets too
METHODS = {
    "pearl": SMOKE,
    "drat": (*SMOKE[:3], "drat", *SMOKE[4:]),
    "maml": ("--env", "point-robot", "--method", "maml", "--preset", "smoke", "--quiet"),
    "maml-drat": ("--env", "point-robot", "--method", "maml-drat", "--preset", "smoke", "--quiet"),
    "mql": ("--env", "point-robot", "--method", "mql", "--preset", "smoke", "--quiet"),
}
# where each base's networks are in its state (and the transfer component's p_ψ)
NETWORKS = {
    "pearl": (("agent",),),
    "drat": (("agent",), ("transfer", "dynamics")),
    "maml": (("policy",),),
    "maml-drat": (("policy",), ("baselines",), ("transfer", "dynamics")),
    "mql": (("nets",),),
}


def tensors(tree):
    """Every tensor in a nested dict / list / tuple."""
    if isinstance(tree, torch.Tensor):
        yield tree
    elif isinstance(tree, dict):
        for v in tree.values():
            yield from tensors(v)
    elif isinstance(tree, (list, tuple)):
        for v in tree:
            yield from tensors(v)


def test_resolution():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if HAVE_CUDA else "cpu")
    with pytest.raises(ValueError, match="valid values: auto, cpu, cuda"):
        resolve_device("tpu")


@pytest.mark.skipif(HAVE_CUDA, reason="needs a machine without CUDA")
@pytest.mark.parametrize("method", ["pearl", "maml", "mql"])
def test_cuda_without_a_gpu_is_exit_2_naming_the_way_out(cli, tmp_path, method):
    args = ("train", *METHODS[method], "--run-dir", tmp_path / "r", "run.device=cuda")
    out = cli(*args, expect=2).output
    flat = " ".join(out.split())
    assert "run.device=cuda" in flat and "run.device=cpu" in flat
    assert "Traceback" not in out
    assert not (tmp_path / "r").exists()


@pytest.mark.skipif(HAVE_CUDA, reason="needs a machine without CUDA")
def test_bench_on_cuda_without_a_gpu_is_exit_2(cli, tmp_path):
    out = cli("bench", "--device", "cuda", "--quick", "--out", tmp_path, expect=2).output
    assert "run.device=cpu" in " ".join(out.split()) and "Traceback" not in out


@pytest.mark.skipif(HAVE_CUDA, reason="needs a machine without CUDA")
def test_auto_on_a_cpu_machine_is_the_cpu_run(cli, tmp_path):
    for device in ("cpu", "auto"):
        cli("train", *SMOKE, "--run-dir", tmp_path / device, f"run.device={device}")
    assert progress_numbers(tmp_path / "cpu") == progress_numbers(tmp_path / "auto")


@pytest.mark.parametrize("method", ["pearl", "maml", "mql"])
def test_eval_takes_a_device(cli, tmp_path, method):
    run = tmp_path / "r"
    cli("train", *METHODS[method], "--run-dir", run, "run.iterations=1")
    cli("eval", run / "checkpoints" / "latest.pt", "--device", "cpu", "--episodes", "1")
    assert json.loads((run / "checkpoints" / "eval.json").read_text())["episodes"] == 1


def test_to_device_moves_nested_tensors_and_dataclasses():
    @dataclass
    class Rows:
        x: torch.Tensor
        y: torch.Tensor | None = None

    t = torch.ones(2)
    moved = to_device({"a": [t, (t,)], "b": Rows(t), "c": 3}, torch.device("cpu"))
    assert moved["a"][0] is t and moved["a"][1][0] is t  # a no-op on the tensor's device
    assert moved["b"].x is t and moved["b"].y is None and moved["c"] == 3


def test_run_threads_caps_xla(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x intra_op_parallelism_threads=9")
    cap_xla_threads(1)
    flags = os.environ["XLA_FLAGS"].split()
    assert flags == [
        "--xla_dump_to=/tmp/x",
        "--xla_cpu_multi_thread_eigen=false",
        "intra_op_parallelism_threads=1",
    ]


@needs_cuda
@pytest.mark.parametrize("method", list(METHODS))
def test_smoke_run_on_cuda(cli, tmp_path, method):
    run = tmp_path / "r"
    cli("train", *METHODS[method], "--run-dir", run, "run.device=cuda")
    rows = progress_numbers(run)
    assert len(rows) == 2
    for key in ("eval/return_test", "env_steps"):
        assert all(math.isfinite(float(r[key])) for r in rows), key
    if method in ("drat", "maml-drat"):  # p_ψ was fitted and targets computed on cuda
        assert all(math.isfinite(float(r["dynamics/heldout_nll_mean"])) for r in rows)
        assert all(math.isfinite(float(r["target/target_mean"])) for r in rows)


@needs_cuda
@pytest.mark.parametrize("method", list(METHODS))
def test_checkpoint_written_on_cuda_evaluates_on_cpu(cli, tmp_path, method):
    run = tmp_path / "r"
    cli("train", *METHODS[method], "--run-dir", run, "run.device=cuda")
    cli("eval", run / "checkpoints" / "latest.pt", "--device", "cpu", "--episodes", "1")
    result = json.loads((run / "checkpoints" / "eval.json").read_text())
    assert math.isfinite(result["mean"])
    # read back without map_location: the networks' tensors were written from the GPU
    saved = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)["base"]
    for path in NETWORKS[method]:
        part = saved
        for key in path:
            part = part[key]
        assert {t.device.type for t in tensors(part)} == {"cuda"}, path


@needs_cuda
@pytest.mark.parametrize("method", ["pearl", "maml", "mql"])
def test_checkpoint_written_on_cpu_evaluates_on_cuda(cli, tmp_path, method):
    run = tmp_path / "r"
    cli("train", *METHODS[method], "--run-dir", run, "run.iterations=1")
    cli("eval", run / "checkpoints" / "latest.pt", "--device", "cuda", "--episodes", "1")
    assert math.isfinite(json.loads((run / "checkpoints" / "eval.json").read_text())["mean"])


@pytest.mark.parametrize(
    "name",
    [pytest.param(n, marks=() if n in RECORDED_FAST else pytest.mark.slow) for n in RECORDED],
)
def test_maml_and_mql_on_cpu_keep_their_recorded_numbers(cli, tmp_path, name):
    run = tmp_path / "r"
    args = ("--preset", "smoke", "--seed", "3", "--quiet", "run.device=cpu")
    cli("train", *RECORDED[name], *args, "--run-dir", run)
    with (RECORDED_DIR / f"{name}.csv").open(newline="") as fh:
        recorded = list(csv.DictReader(fh))
    assert_matches_recorded(progress_numbers(run), recorded)
