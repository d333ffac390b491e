"""drat sweep --executor local | ray | submitit: the same numbers on every engine, retries
that resume, a driver killed mid-sweep, the shared-directory check, missing extras.

One local Ray instance (2 CPUs) serves the module and is shut down at its end; submitit
runs its jobs through its local executor. Tests of an engine that is not installed skip.
All tests of this module run in one pytest-xdist worker (one Ray instance, one reference
sweep).
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import pytest
from conftest import progress_numbers

from drat_cli.runlock import DirectoryLock, LockError

pytestmark = pytest.mark.xdist_group("executors")

GRID = (
    "--env",
    "point-robot",
    "--method",
    "pearl",
    "--method",
    "air",
    "--seeds",
    "2",
    "--preset",
    "smoke",
    "--threads",
    "1",
)
RUNS = ("pearl/seed0", "pearl/seed1", "air/seed0", "air/seed1")
PEARL_GRID = ("--env", "point-robot", "--method", "pearl", "--seeds", "2", "--preset", "smoke")
PEARL_GRID += ("--threads", "1")
PEARL_RUNS = ("pearl/seed0", "pearl/seed1")
ONE_RUN = ("--env", "point-robot", "--method", "pearl", "--seeds", "1", "--preset", "smoke")
SUBMITIT = ("--executor", "submitit", "--submitit-cluster", "local")
ENGINE_ARGS = {"local": ("--executor", "local"), "ray": ("--executor", "ray"), "submitit": SUBMITIT}


def needs(package: str):
    return pytest.importorskip(
        package, reason=f"the {package} extra is not installed (pip install 'drat-cli[{package}]')"
    )


def installed(package: str) -> bool:
    try:
        return importlib.util.find_spec(package) is not None
    except (ImportError, ValueError):  # ValueError: sys.modules[package] is None
        return False


def engines(*names: str, slow: tuple[str, ...] = ()) -> list:
    """Parameters for the `engine` fixture: an engine whose extra is missing is skipped
    before the module's fixtures (the reference sweeps) are made for it."""
    out = []
    for name in names:
        marks = [pytest.mark.slow] if name in slow else []
        if name != "local" and not installed(name):
            reason = f"the {name} extra is not installed (pip install 'drat-cli[{name}]')"
            marks.append(pytest.mark.skip(reason=reason))
        out.append(pytest.param(name, marks=marks))
    return out


def flat(out: str) -> str:
    assert "Traceback" not in out, out
    return " ".join(out.split())


def run_dir(sweep: Path, run: str) -> Path:
    return sweep / "point-robot" / run


def local_sweep(sweep: Path, grid: tuple[str, ...]) -> list[str]:
    """`grid` through the local pool (--jobs 2), in a fresh interpreter that then reports
    which of ray and submitit it imported."""
    script = textwrap.dedent(
        f"""
        import json, sys
        from drat_cli.cli import main
        main({["sweep", *grid, "--jobs", "2", "--sweep-dir", str(sweep)]!r},
             standalone_mode=False)
        print(json.dumps([m for m in ("ray", "submitit") if m in sys.modules]))
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "DRAT_FAULT"}
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600
    )
    assert out.returncode == 0, out.stdout + out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, list[str]]:
    """PEARL_GRID (pearl, seeds 0 and 1) through the local pool, and the engines that
    sweep imported."""
    sweep = tmp_path_factory.mktemp("reference") / "local"
    return sweep, local_sweep(sweep, PEARL_GRID)


@pytest.fixture(scope="module")
def grid_reference(tmp_path_factory) -> Path:
    """GRID (pearl and air, seeds 0 and 1) through the local pool."""
    sweep = tmp_path_factory.mktemp("grid-reference") / "local"
    assert local_sweep(sweep, GRID) == []
    return sweep


@pytest.fixture(scope="module")
def ray_instance():
    """A local Ray instance with 2 CPUs for the module; the ray executor joins it."""
    ray = needs("ray")
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=256 * 1024**2,
        log_to_driver=False,
    )
    yield ray
    ray.shutdown()


@pytest.fixture
def engine(request):
    """An executor name, with what it needs (the module's Ray instance, submitit)."""
    name = request.param
    if name == "ray":
        request.getfixturevalue("ray_instance")
    elif name == "submitit":
        needs("submitit")
    return name


def same_numbers(sweep: Path, reference: Path, runs=RUNS) -> None:
    for run in runs:
        assert progress_numbers(run_dir(sweep, run)) == progress_numbers(run_dir(reference, run)), (
            run
        )


# -- lazy imports and missing extras -------------------------------------------------------
@pytest.mark.processes
def test_a_local_sweep_imports_neither_ray_nor_submitit(reference):
    sweep, imported = reference
    assert imported == []
    assert all(len(progress_numbers(run_dir(sweep, r))) == 2 for r in PEARL_RUNS)


@pytest.mark.parametrize("name", ["ray", "submitit"])
def test_a_missing_extra_is_exit_2_with_the_install_hint(cli, tmp_path, monkeypatch, name):
    monkeypatch.setitem(sys.modules, name, None)  # `import NAME` fails as if not installed
    monkeypatch.delitem(sys.modules, f"drat_cli.executors.{name}", raising=False)
    result = cli("sweep", *ONE_RUN, "--executor", name, "--sweep-dir", tmp_path / "s", expect=2)
    out = flat(result.output)
    assert f"pip install 'drat-cli[{name}]'" in out
    assert not (tmp_path / "s" / "point-robot").exists()  # nothing ran


# -- the same numbers on every engine ------------------------------------------------------
@pytest.mark.slow
@pytest.mark.processes
@pytest.mark.parametrize("engine", engines("ray", "submitit"), indirect=True)
def test_the_grid_gives_the_numbers_of_the_local_pool(engine, cli, tmp_path, grid_reference):
    sweep = tmp_path / engine
    out = cli("sweep", *GRID, *ENGINE_ARGS[engine], "--jobs", "2", "--sweep-dir", sweep).output
    assert "4/4 runs finished" in flat(out)
    same_numbers(sweep, grid_reference)


# -- retries, failures ---------------------------------------------------------------------
@pytest.mark.processes
@pytest.mark.parametrize(
    "engine", engines("local", "ray", "submitit", slow=("ray", "submitit")), indirect=True
)
def test_a_killed_run_is_retried_and_a_refused_one_is_shown_while_the_others_go_on(
    engine, cli, tmp_path, monkeypatch, reference
):
    """pearl seed 0's trainer is killed (os._exit(137)) right after its first checkpoint,
    once: the retry resumes at iteration 1, past the fault point. Seed 1 is held by another
    process: its trainer is refused (exit 2), is not retried, and the sweep shows the tail
    of its log. One sweep for both (each costs a trainer process)."""
    sweep = tmp_path / engine
    held = run_dir(sweep, "pearl/seed1")
    held.mkdir(parents=True)
    config = cli("config", "show", "--env", "point-robot", "--method", "pearl", "--preset", "smoke")
    (held / "config.yaml").write_text(config.output)
    monkeypatch.setenv("DRAT_FAULT", "after-checkpoint:0")
    args = ("sweep", *PEARL_GRID, *ENGINE_ARGS[engine], "--jobs", "2", "--sweep-dir", sweep)
    with DirectoryLock(held, "run directory"):
        out = flat(cli(*args, "--retries", "1", expect=2).output)
    assert "retrying point-robot · pearl · seed 0 (killed, exit 137; attempt 2 of 2)" in out
    assert "failed point-robot · pearl · seed 1 (exit 2); see" in out
    assert "│ error: the run directory" in out and "in use by another drat process" in out
    assert "retrying point-robot · pearl · seed 1" not in out
    assert "1/2 runs finished" in out and "1 run(s) of the sweep failed" in out
    same_numbers(sweep, reference[0], ["pearl/seed0"])
    log = (sweep / "point-robot" / "pearl" / "seed0.log").read_text()
    first, retry = log.split("--- drat sweep: attempt 2 (resuming the run) ---")
    assert "run directory:" in first and "iteration 1/2" not in first  # killed before it
    assert "iteration 2/2" in retry and "iteration 1/2" not in retry  # resumed, not restarted
    assert "starting it again" not in retry


# -- the driver killed mid-sweep -----------------------------------------------------------
def wait_until_free(runs: list[Path], timeout: float = 60.0) -> None:
    """Trainers of a Ray instance whose driver was killed die with its workers, a few
    seconds later (docs/scaling.md): wait until no run directory is held."""
    deadline = time.monotonic() + timeout
    for run in runs:
        while run.is_dir():
            try:
                DirectoryLock(run, "run directory").acquire().release()
                break
            except LockError:
                assert time.monotonic() < deadline, f"{run} is still held"
                time.sleep(0.2)


@pytest.mark.processes
@pytest.mark.parametrize("engine", engines("local", "ray", slow=("local", "ray")), indirect=True)
def test_a_sweep_whose_driver_was_killed_skips_finished_runs_and_resumes_the_others(
    engine, cli, tmp_path, reference
):
    sweep = tmp_path / engine
    # one run at a time: seed 0 finishes, then the driver is killed while seed 1 trains:
    # the local pool's driver alone (its trainer must die with it), Ray's process group
    cmd = [sys.executable, "-m", "drat_cli", "sweep", *PEARL_GRID, *ENGINE_ARGS[engine]]
    env = {k: v for k, v in os.environ.items() if k not in ("DRAT_FAULT", "RAY_ADDRESS")}
    driver = subprocess.Popen(
        [*cmd, "--jobs", "1", "--sweep-dir", str(sweep)],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    csv = run_dir(sweep, "pearl/seed1") / "progress.csv"
    deadline = time.monotonic() + 300
    while not (csv.is_file() and len(csv.read_text().splitlines()) >= 2):
        assert driver.poll() is None and time.monotonic() < deadline, "the sweep ended early"
        time.sleep(0.01)
    if engine == "local":
        os.kill(driver.pid, signal.SIGKILL)
    else:
        os.killpg(driver.pid, signal.SIGKILL)
    driver.wait()
    wait_until_free([run_dir(sweep, r) for r in PEARL_RUNS])

    from drat_cli.sweep_run import RunSpec, run_state

    def state(run: str) -> str:
        return run_state(RunSpec("point-robot", "pearl", int(run[-1]), run_dir(sweep, run)), 2)

    assert state("pearl/seed0") == "finished"
    if engine == "local":  # killed with the driver, after its first iteration
        assert state("pearl/seed1") == "resume"
    before = os.stat(run_dir(sweep, "pearl/seed0") / "progress.csv").st_mtime_ns
    out = cli("sweep", *PEARL_GRID, *ENGINE_ARGS[engine], "--sweep-dir", sweep).output
    assert "2/2 runs finished" in flat(out)
    assert os.stat(run_dir(sweep, "pearl/seed0") / "progress.csv").st_mtime_ns == before
    if engine == "local":
        log = (sweep / "point-robot" / "pearl" / "seed1.log").read_text()
        assert "run directory:" not in log  # this sweep's trainer resumed it: not a new run
    same_numbers(sweep, reference[0], PEARL_RUNS)


# -- ray: the shared directory, starting and joining -----------------------------------------
@pytest.mark.slow  # a real Ray instance: ~3 s to start quiet, tens of seconds on a busy machine
def test_ray_refuses_a_sweep_directory_its_nodes_cannot_see(
    cli, tmp_path, monkeypatch, ray_instance
):
    import drat_cli.executors.ray as ray_executor

    def unseen(sweep_dir):  # the node looks where the driver wrote nothing
        return sweep_dir / f"{ray_executor.SENTINEL_PREFIX}elsewhere", "token"

    monkeypatch.setattr(ray_executor, "write_sentinel", unseen)
    sweep = tmp_path / "s"
    out = flat(cli("sweep", *ONE_RUN, "--executor", "ray", "--sweep-dir", sweep, expect=2).output)
    assert f"the sweep directory '{sweep}' is not shared with every Ray node" in out
    assert "nothing was submitted" in out
    assert not (sweep / "point-robot").exists()


@pytest.mark.slow  # a real Ray instance: ~3 s to start quiet, tens of seconds on a busy machine
def test_ray_leaves_no_sentinel_behind(tmp_path, ray_instance):
    from drat_cli.executors.ray import RayExecutor

    RayExecutor(None, 0, 1).check_shared(tmp_path)
    assert list(tmp_path.iterdir()) == []


def fake_ray(monkeypatch, calls: list):
    """A stand-in for the ray package that records what the executor asks of it."""

    class Remote:
        def __init__(self, fn):
            self.fn = fn

        def options(self, **kw):
            calls.append(("options", self.fn.__name__, kw))
            return self

        def remote(self, *args):
            return object()

    ray = types.ModuleType("ray")
    ray.remote = Remote  # type: ignore[attr-defined]
    ray.is_initialized = lambda: False  # type: ignore[attr-defined]
    ray.init = lambda **kw: calls.append(("init", kw))  # type: ignore[attr-defined]
    ray.shutdown = lambda: calls.append(("shutdown",))  # type: ignore[attr-defined]
    ray.cancel = lambda ref, force: calls.append(("cancel", force))  # type: ignore[attr-defined]
    util = types.ModuleType("ray.util")
    strategies = types.ModuleType("ray.util.scheduling_strategies")
    strategies.NodeAffinitySchedulingStrategy = object  # type: ignore[attr-defined]
    for name, module in (
        ("ray", ray),
        ("ray.util", util),
        ("ray.util.scheduling_strategies", strategies),
    ):
        monkeypatch.setitem(sys.modules, name, module)
    # a copy of drat_cli.executors.ray bound to the stand-in (the real module is untouched)
    import importlib.util

    import drat_cli.executors

    path = Path(drat_cli.executors.__file__).parent / "ray.py"
    spec = importlib.util.spec_from_file_location("drat_ray_executor_on_a_fake_ray", path)
    assert spec is not None and spec.loader is not None
    ray_executor = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ray_executor)

    monkeypatch.setattr(ray_executor.RayExecutor, "check_shared", lambda self, d: None)
    return ray_executor


def test_ray_starts_a_local_instance_without_the_dashboard_or_joins_an_address(
    tmp_path, monkeypatch
):
    from drat_cli.executors import RunJob

    calls: list = []
    ray_executor = fake_ray(monkeypatch, calls)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    ex = ray_executor.RayExecutor(None, retries=2, local_cpus=2)
    ex.start(tmp_path)
    (_, kw), *_ = calls
    assert kw["address"] == "local" and kw["num_cpus"] == 2 and kw["include_dashboard"] is False
    job = RunJob("point-robot", "pearl", 0, str(tmp_path / "r"), "smoke", (), 3, 2)
    ex.submit(job)
    assert calls[-1] == (
        "options",
        "_run",
        {"num_cpus": 3, "max_retries": 2, "retry_exceptions": False, "name": f"drat {job.label}"},
    )
    ex.close()
    assert calls[-2:] == [("cancel", True), ("shutdown",)]  # it started the instance: it stops it
    calls.clear()
    monkeypatch.setenv("RAY_ADDRESS", "ray://head:10001")
    joined = ray_executor.RayExecutor(None, retries=2, local_cpus=2)
    joined.start(tmp_path)
    (_, kw), *_ = calls
    assert kw["address"] == "ray://head:10001" and "num_cpus" not in kw
    joined.close()
    assert ("shutdown",) not in calls  # a cluster it joined is left running
    calls.clear()
    ray_executor.RayExecutor("10.0.0.1:6379", 2, 2).start(tmp_path)  # --ray-address wins
    assert calls[0][1]["address"] == "10.0.0.1:6379"


# -- submitit: SLURM parameters ------------------------------------------------------------
def test_submitit_passes_the_slurm_options_and_refuses_without_slurm(cli, tmp_path, monkeypatch):
    submitit = needs("submitit")
    from drat_cli.executors import RunJob
    from drat_cli.executors.submitit import SubmititExecutor, SweepRun

    assert issubclass(SweepRun, submitit.helpers.Checkpointable)  # requeued on preemption
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "srun").write_text("#!/bin/sh\nexit 0\n")
    (fake / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}{os.pathsep}{os.environ['PATH']}")
    ex = SubmititExecutor("slurm", "long", 600, None, 8)
    ex.start(tmp_path)
    job = RunJob("point-robot", "pearl", 3, str(tmp_path / "r"), "smoke", (), 2, 2)
    ex.executor.update_parameters(**ex.parameters(job))
    params = ex.executor._executor.parameters
    assert params["partition"] == "long" and params["time"] == 600
    assert params["cpus_per_task"] == 2 and params["mem"] == "8GB"  # cpus: the run's threads
    assert params["job_name"] == "drat-point-robot-pearl-s3"
    monkeypatch.setenv("PATH", str(tmp_path / "nothing"))
    out = flat(
        cli(
            "sweep", *ONE_RUN, "--executor", "submitit", "--sweep-dir", tmp_path / "s", expect=2
        ).output
    )
    assert "SLURM's srun is not on PATH" in out and "--submitit-cluster local" in out
