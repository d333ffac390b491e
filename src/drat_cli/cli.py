"""The `drat` command line. Every command turns known failures into one-paragraph errors."""

from __future__ import annotations

import functools
import json
import sys
from datetime import datetime
from pathlib import Path

import click
from rich.console import Console
from rich.table import Table

from drat_cli import __version__
from drat_cli.json_safe import json_safe

console = Console()
err_console = Console(stderr=True)

DEFAULTS = {
    "base": "pearl",
    "relabel": "air (return for shared-reward envs)",
    "target": "dr2 (trace retrace)",
}


class UserError(click.ClickException):
    """Printed as a single paragraph (no traceback), exit code 2."""

    exit_code = 2

    def show(self, file=None) -> None:
        err_console.print(
            f"[bold red]error:[/] {self.message}", highlight=False, soft_wrap=True, markup=True
        )

    def __init__(self, message: str, exit_code: int | None = None) -> None:
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code  # type: ignore[misc]  # click reads it per instance


# the library's error types, by module: an error of a module that was never imported cannot
# have been raised, so the handler looks them up in sys.modules instead of importing torch
# (through drat_cli.train and drat_cli.checkpoint) before every command. An error with its
# own `exit_code` (train.DivergedError 3, DiskFullError 4, InterruptedRun 130 / 143) keeps it.
USER_ERRORS = (
    ("drat_cli.config", "ConfigError"),
    ("drat_cli.discovery", "PluginError"),
    ("drat_cli.checkpoint", "CheckpointError"),
    ("drat_cli.train", "RunError"),
    ("drat_cli.runlock", "LockError"),
)


def loaded_errors(names: tuple[tuple[str, str], ...]) -> tuple[type[BaseException], ...]:
    return tuple(
        getattr(sys.modules[module], name) for module, name in names if module in sys.modules
    )


def friendly_errors(fn):
    """Turn the library's own error types (and OS errors on files) into UserError: exit 2,
    or the error's own exit code (docs/running.md has the table)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:  # a training run says more itself (train.InterruptedRun)
            raise UserError(
                "interrupted (SIGINT) before the command finished; a sweep or a run goes on "
                "from where it stopped when the same command is run again (a run: `drat train "
                "--resume DIR`).",
                exit_code=130,
            ) from None
        except Exception as exc:
            if isinstance(exc, loaded_errors(USER_ERRORS)):
                code = getattr(exc, "exit_code", None)
                raise UserError(escape(str(exc)), code if isinstance(code, int) else None) from None
            if isinstance(exc, OSError):  # a folder or file the command cannot use
                where = f" {exc.filename!r}" if exc.filename else ""
                raise UserError(
                    escape(f"cannot use{where}: {exc.strerror or exc}; nothing else was changed.")
                ) from None
            raise

    return wrapper


def escape(text: str) -> str:
    """Messages may hold [brackets] (ranges, shapes) that rich would read as markup."""
    from rich.markup import escape as rich_escape

    return rich_escape(text)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="drat")
def main() -> None:
    """drat: sample-transfer meta-RL (DRaT and the baselines it is compared with)."""
    from drat_cli.perf import tune_allocator

    tune_allocator()


# -- train ---------------------------------------------------------------------------
def plugin_options(fn):
    fn = click.option("--env", "env", default=None, help="task family (see `drat list envs`)")(fn)
    fn = click.option(
        "--base",
        default=None,
        help="meta-RL base: pearl, maml, mql (see `drat list bases`) [the method's base, else "
        "pearl]",
    )(fn)
    fn = click.option("--relabel", default=None, help=f"relabeler [{DEFAULTS['relabel']}]")(fn)
    fn = click.option("--target", default=None, help=f"value target [{DEFAULTS['target']}]")(fn)
    fn = click.option(
        "--method",
        default=None,
        help="a method (`drat list methods`: pearl, htr, hfr, air, ist, dr, drat, drat-paper, "
        "maml, maml-drat, mql): sets --relabel and --target, and the base unless --base is "
        "given [drat]",
    )(fn)
    fn = click.option("--preset", default=None, help="registry preset: paper, quick, smoke, ...")(
        fn
    )
    fn = click.option(
        "--config",
        "config_file",
        type=click.Path(),
        default=None,
        help="YAML file merged after the preset",
    )(fn)
    fn = click.option("--backend", default=None, help="simulator backend (config env.backend)")(fn)
    return fn


def compose_from_options(
    env,
    base,
    relabel,
    target,
    method,
    preset,
    config_file,
    backend,
    overrides,
    seed=None,
    sources=None,
):
    from drat_cli.compose import compose, parse_overrides
    from drat_cli.config import ConfigError
    from drat_cli.methods import resolve_run_plugins

    if env is None:
        from drat_cli import discovery

        raise ConfigError(f"--env is required; valid envs: {', '.join(discovery.names('envs'))}.")
    base, relabel, target, label = resolve_run_plugins(env, base, relabel, target, method)
    if seed is not None:
        given = parse_overrides(list(overrides)).get("run", {}).get("seed")
        if given is not None and str(given) != str(seed):
            raise ConfigError(
                f"--seed {seed} and the override run.seed={given} disagree; give one of them."
            )
    overrides = [f"run.method={label}", *overrides]
    if seed is not None:
        overrides.append(f"run.seed={seed}")
    return compose(
        env,
        base,
        relabel,
        target,
        preset=preset,
        config_file=config_file,
        overrides=overrides,
        backend=backend,
        sources=sources,
        method=label,
    )


@main.command(context_settings={"ignore_unknown_options": False})
@plugin_options
@click.option("--seed", type=int, default=None, help="run.seed")
@click.option(
    "--run-dir",
    type=click.Path(file_okay=False),
    default=None,
    help=(
        "where the run is written [runs/ENV-BASE-METHOD-sSEED-YYYYMMDD-HHMMSS, METHOD being "
        "run.method: the method's name, else RELABEL+TARGET]"
    ),
)
@click.option(
    "--resume",
    "resume_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="continue the run in this directory from its latest checkpoint",
)
@click.option("--quiet", is_flag=True, help="no live display")
@click.argument("overrides", nargs=-1)
@friendly_errors
def train(
    env,
    base,
    relabel,
    target,
    method,
    preset,
    config_file,
    backend,
    seed,
    run_dir,
    resume_dir,
    quiet,
    overrides,
):
    """Train an agent. OVERRIDES are key=value pairs, e.g. base.meta_batch=8 run.iterations=50.

    Exit codes: 0 done, 2 a clear error (nothing changed), 3 training produced NaN or inf
    (stopped before writing that iteration), 4 the disk is full (the last checkpoint is
    intact), 130 / 143 interrupted by SIGINT / SIGTERM (resume it); see docs/running.md.
    """
    from drat_cli.config import ConfigError
    from drat_cli.runlock import DirectoryLock

    if resume_dir:  # a run another process holds is refused before torch loads (seconds)
        DirectoryLock(Path(resume_dir), "run directory").refuse_if_held()
    from drat_cli.train import resume_run
    from drat_cli.train import train as run_training

    if resume_dir:
        given = [
            n
            for n, v in (
                ("--env", env),
                ("--base", base),
                ("--relabel", relabel),
                ("--target", target),
                ("--method", method),
                ("--preset", preset),
                ("--config", config_file),
                ("--backend", backend),
                ("--seed", seed),
                ("--run-dir", run_dir),
            )
            if v is not None
        ]
        if given:
            raise ConfigError(
                f"--resume continues a run with its own config; drop {', '.join(given)} "
                "(only run.* overrides such as run.iterations=100 may be given)."
            )
        last = resume_run(Path(resume_dir), list(overrides), quiet=quiet, console=console)
    else:
        cfg = compose_from_options(
            env, base, relabel, target, method, preset, config_file, backend, overrides, seed
        )
        if run_dir is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            run_dir = (
                f"runs/{cfg.env.name}-{cfg.base.name}-{cfg.run.method}-s{cfg.run.seed}-{stamp}"
            )
        path = Path(run_dir)
        last = run_training(cfg, path, resume=False, quiet=quiet, console=console)
    if last:  # a run returns after its last iteration: the count the progress lines use
        done = int(last["iteration"]) + 1
        console.print(
            f"finished {done}/{done} iterations: env steps {int(last['env_steps']):,}, "
            f"test return {last.get('eval/return_test', float('nan')):.3f}, "
            f"train return {last.get('eval/return_train', float('nan')):.3f}"
        )


# -- eval ----------------------------------------------------------------------------
@main.command("eval")
@click.argument("checkpoint", type=click.Path())
@click.option(
    "--tasks", "split", type=click.Choice(["test", "train"]), default="test", show_default=True
)
@click.option(
    "--episodes", type=int, default=None, help="evaluation repeats per task [base.num_evals]"
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--backend", default=None, help="evaluate on another simulator backend")
@click.option(
    "--device",
    type=click.Choice(["auto", "cpu", "cuda"]),
    default=None,
    help="where the networks run [the checkpoint's run.device]",
)
@friendly_errors
def eval_cmd(checkpoint, split, episodes, seed, backend, device):
    """Evaluate a saved agent on the test (or train) tasks; writes eval.json beside it."""
    from drat_cli.config import ConfigError
    from drat_cli.train import evaluate_checkpoint

    if episodes is not None and episodes < 1:
        raise ConfigError(f"--episodes must be at least 1 (got {episodes}).")
    path = Path(checkpoint)
    with console.status(f"evaluating {path} on the {split} tasks"):
        result = evaluate_checkpoint(path, split, episodes, seed, backend, device)
    table = Table(title=f"{result['env']} · {split} tasks · iteration {result['iteration']}")
    table.add_column("task", justify="right")
    table.add_column("return", justify="right")
    for task, ret in zip(result["task_ids"], result["per_task"], strict=True):
        table.add_row(str(task), f"{ret:.4f}")
    table.add_section()
    table.add_row("mean ± std", f"{result['mean']:.4f} ± {result['std']:.4f}")
    console.print(table)
    out = path.parent / "eval.json"
    text = json.dumps(json_safe(result), indent=2, allow_nan=False) + "\n"
    try:
        if path.parent.name == "checkpoints":  # a run's checkpoint: its manifest lists it
            from drat_cli import manifest

            manifest.record_if_run(path.parent.parent, out)
        out.write_text(text)
    except OSError as exc:  # a read-only run: the results above stand, only the file is missing
        err_console.print(
            f"[bold yellow]warning:[/] could not write {escape(str(out))} "
            f"({escape(exc.strerror or str(exc))}); the results are the table above.",
            highlight=False,
            soft_wrap=True,
        )
        return
    console.print(f"wrote {out}")


# -- list / config / envs ------------------------------------------------------------
@main.command("list")
@click.argument("group", required=False)
@friendly_errors
def list_cmd(group):
    """List plugins (envs, backends, bases, relabelers, targets) and whether they load, or
    the registry's methods (`drat list methods`): what each `--method` chooses."""
    from drat_cli.discovery import PluginError, list_plugins

    if group == "methods":
        list_methods()
        return
    try:
        rows = list_plugins(group)
    except PluginError as exc:
        raise PluginError(f"{exc} `drat list methods` lists the registry's methods.") from None
    table = Table(title="drat plugins")
    for col in ("name", "group", "distribution", "version", "status"):
        table.add_column(col, overflow="fold")
    for r in rows:
        style = status_style(r.status)
        table.add_row(r.name, r.group, r.distribution, r.version, escape(r.status), style=style)
    console.print(table)
    warn_stray_entry_points()


def list_methods() -> None:
    """One row per registry/methods/*.yaml: its base, relabelers and target."""
    from drat_cli.config import registry_names
    from drat_cli.methods import method_spec

    table = Table(title="drat methods (registry/methods)")
    for col in ("method", "base", "relabel", "relabel (shared reward)", "target"):
        table.add_column(col, overflow="fold")
    for name in registry_names("methods"):
        spec = method_spec(name)
        relabel = str(spec["relabel"])
        shared = str(spec.get("relabel_shared_reward", relabel))
        table.add_row(name, str(spec.get("base") or "pearl"), relabel, shared, str(spec["target"]))
    console.print(table)


@main.command("check")
@click.argument("names", nargs=-1)
@friendly_errors
def check_cmd(names):
    """Check plugins against drat's protocols (every plugin when no NAME is given).

    Each plugin is built from its Config's defaults and checked: its members, their types
    and signatures (drat_cli.api), a family's config keys and its reward(..., dense=True),
    a target's targets on small windows, and a state_dict() round trip through
    torch.load(weights_only=True). One line per problem; exit code 1 when there is one.
    """
    from drat_cli.plugin_checks import check_names

    results = check_names(list(names))
    table = Table(title="drat check")
    for col in ("name", "group", "distribution", "version", "problem"):
        table.add_column(col, overflow="fold")
    for r in results:
        for problem in r.problems or ("ok",):
            style = "" if problem == "ok" else "red"
            table.add_row(r.name, r.group, r.distribution, r.version, escape(problem), style=style)
    console.print(table)
    warn_stray_entry_points()
    failed = sum(1 for r in results if r.problems)
    if failed:
        click.echo(f"{failed} of {len(results)} plugin(s) have problems.", err=True)
        sys.exit(1)


def status_style(status: str) -> str:
    if status == "ok":
        return ""
    return "yellow" if status.startswith(("shadowed", "ok, slow import")) else "red"


def warn_stray_entry_points() -> None:
    """One warning per entry point in a `drat.*` group drat does not read (a typo)."""
    from drat_cli.discovery import stray_entry_points

    for stray in stray_entry_points():
        err_console.print(
            f"[bold yellow]warning:[/] {escape(stray.warning())}", highlight=False, soft_wrap=True
        )


@main.group("config")
def config_group():
    """Inspect composed configs."""


@config_group.command("show")
@plugin_options
@click.option("--seed", type=int, default=None)
@click.option(
    "--sources", is_flag=True, help="first list the layers applied, in order (later wins)"
)
@click.argument("overrides", nargs=-1)
@friendly_errors
def config_show(
    env, base, relabel, target, method, preset, config_file, backend, seed, sources, overrides
):
    """Print the resolved YAML for these choices."""
    from drat_cli.config import to_yaml

    applied: list[str] = []
    cfg = compose_from_options(
        env,
        base,
        relabel,
        target,
        method,
        preset,
        config_file,
        backend,
        overrides,
        seed,
        sources=applied,
    )
    if sources:
        lines = ["# composed from the plugins' Config defaults, then (later wins):"]
        click.echo("\n".join([*lines, *(f"#   {s}" for s in applied)]))
    click.echo(to_yaml(cfg), nl=False)


@main.group("envs")
def envs_group():
    """Task families."""


@envs_group.command("show")
@click.argument("name")
@friendly_errors
def envs_show(name):
    """Describe a task family: sizes, horizon, varying parameters, reward."""
    from drat_cli import discovery

    family = discovery.load("envs", name)()
    table = Table(title=name, show_header=False)
    table.add_column("what", style="bold")
    table.add_column("value", overflow="fold")
    for key, value in family.describe().items():
        table.add_row(str(key), str(value))
    console.print(table)


# -- plot ----------------------------------------------------------------------------
@main.command("plot")
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option(
    "--reps",
    type=click.IntRange(min=100),
    default=2000,
    show_default=True,
    help="bootstrap replications of each confidence interval (a sweep's statistics)",
)
@friendly_errors
def plot_cmd(directory, reps):
    """Draw PNGs for a run directory or a sweep directory into DIRECTORY/plots.

    A sweep gets one figure per family (test return vs env steps, mean ± std over seeds, a
    line per method; a second panel without any method that is off the others' scale),
    diagnostics figures, and summary.md with first, final, last-3 and AUC returns, and
    the rliable statistics of the AUC and the last-3 score (IQM with 95 % stratified-
    bootstrap CIs, probabilities of improvement, performance profiles in
    plots/ENV-statistics.png; docs/results.md says how they are read). An
    optional SWEEP/references.json ({env: {label: return}}) adds horizontal lines.
    Runs still training (fewer iterations than their config asks for) are left out and
    listed, so a sweep can be plotted while it runs.
    """
    from drat_cli.plots import plot_run, plot_sweep
    from drat_cli.train import RunError

    path = Path(directory)
    left_out: list[str] = []
    if (path / "sweep.json").is_file():
        try:
            with console.status("drawing the sweep's figures and bootstrapping its statistics"):
                written = plot_sweep(path, reps, left_out)
        except ValueError as exc:  # a malformed references.json: name the file, no traceback
            raise RunError(str(exc)) from None
    elif (path / "progress.csv").is_file():
        written = plot_run(path)
    else:
        raise RunError(
            f"{str(path)!r} is neither a run directory (progress.csv) nor a sweep "
            "directory (sweep.json)."
        )
    for p in written:
        console.print(f"wrote {p}")
    if left_out:
        console.print(f"left out {len(left_out)} unfinished runs: {'; '.join(left_out)}")


@main.command("sweep")
@click.option("--env", "envs", multiple=True, required=True, help="task family (repeatable)")
@click.option(
    "--method",
    "methods",
    multiple=True,
    required=True,
    help="method (repeatable; see `drat list methods`): pearl, htr, hfr, air, ist, dr, drat, "
    "drat-paper, maml, maml-drat, mql",
)
@click.option(
    "--seeds",
    default="3",
    show_default=True,
    help="N (seeds 0..N-1), a range 3-5, a list 0,2,7, or a mix 0,4-6",
)
@click.option("--preset", default=None)
@click.option(
    "--jobs",
    type=int,
    default=None,
    help="runs at a time [1; with ray or submitit: every pending run, the engine queues them]",
)
@click.option(
    "--sweep-dir",
    type=click.Path(file_okay=False),
    default=None,
    help="[sweeps/TIME]; run again with the same folder to continue a sweep",
)
@click.option(
    "--executor",
    type=click.Choice(["local", "ray", "submitit"]),
    default="local",
    show_default=True,
    help="where runs execute: child processes here, Ray tasks, or SLURM jobs (docs/scaling.md)",
)
@click.option(
    "--threads",
    type=int,
    default=None,
    help="torch threads per run (ray: its num_cpus) [local: cores // jobs; ray, submitit: 1]",
)
@click.option(
    "--retries",
    type=int,
    default=None,
    help="times a killed run is started again, resuming from its checkpoint "
    "[local: 0; ray, submitit: 2]",
)
@click.option(
    "--ray-address",
    envvar="RAY_ADDRESS",
    default=None,
    help="Ray cluster to join (or RAY_ADDRESS) [a local Ray instance]",
)
@click.option(
    "--submitit-cluster",
    type=click.Choice(["slurm", "local"]),
    default="slurm",
    show_default=True,
    help="submitit's SLURM executor, or its local executor (jobs on this machine)",
)
@click.option("--slurm-partition", default=None, help="SLURM partition [the cluster's default]")
@click.option(
    "--slurm-time",
    "slurm_time",
    type=int,
    default=24 * 60,
    show_default=True,
    help="a job's time limit in minutes (a job that reaches it is requeued and resumes)",
)
@click.option("--slurm-cpus", type=int, default=None, help="CPUs per job [--threads]")
@click.option("--slurm-mem", "slurm_mem", type=int, default=None, help="memory per job in GB")
@click.argument("overrides", nargs=-1)
@friendly_errors
def sweep_cmd(
    envs,
    methods,
    seeds,
    preset,
    jobs,
    sweep_dir,
    executor,
    threads,
    retries,
    ray_address,
    submitit_cluster,
    slurm_partition,
    slurm_time,
    slurm_cpus,
    slurm_mem,
    overrides,
):
    """Run every env × method × seed as its own process, resumably."""
    from drat_cli.config import ConfigError
    from drat_cli.executors import ExecutorOptions
    from drat_cli.sweep import Engine, parse_seeds, run_sweep

    seeds = parse_seeds(seeds)
    for name, value in (
        ("--slurm-time", slurm_time),
        ("--slurm-cpus", slurm_cpus),
        ("--slurm-mem", slurm_mem),
    ):
        if value is not None and value < 1:
            raise ConfigError(f"{name} must be at least 1 (got {value}).")
    if sweep_dir is None:
        sweep_dir = f"sweeps/{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    engine = Engine(
        executor,
        ExecutorOptions(
            ray_address=ray_address,
            submitit_cluster=submitit_cluster,
            slurm_partition=slurm_partition,
            slurm_time_min=slurm_time,
            slurm_cpus=slurm_cpus,
            slurm_mem_gb=slurm_mem,
        ),
        retries=retries,
        threads=threads,
    )
    failed = run_sweep(
        Path(sweep_dir),
        list(envs),
        list(methods),
        seeds,
        preset,
        jobs,
        list(overrides),
        console,
        engine,
    )
    if failed:
        raise UserError(
            f"{failed} run(s) of the sweep failed; their logs are named above. "
            f"Run the same command again to retry them."
        )


@main.command("bench")
@click.option("--quick", is_flag=True, help="fewer rounds (noisier numbers)")
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), default="bench/results", show_default=True
)
@click.option(
    "--device",
    type=click.Choice(["auto", "cpu", "cuda"]),
    default="cpu",
    show_default=True,
    help="where the networks run (cuda: results in pearl_cuda.json)",
)
@click.option(
    "--preset",
    type=click.Choice(["cpu", "quick", "paper"]),
    default=None,
    help="the PEARL update at this preset's sizes, 1 and 2 threads (pearl_PRESET.json)",
)
@click.option(
    "--env",
    default="point-robot-goal-params-sparse",
    show_default=True,
    help="the family whose sizes --preset measures",
)
@friendly_errors
def bench_cmd(quick, out_dir, device, preset, env):
    """PEARL gradient steps/s vs this machine's GEMM rate, and collection env steps/s.

    With --preset: the update at that preset's sizes, for 1 and 2 threads, as fractions of
    the GEMM rate of its own shapes and of a 1024³ GEMM's (docs/benchmarks.md)."""
    from drat_cli.bench import run_pearl_bench, run_preset_bench

    if preset is not None:
        with console.status(f"benchmarking the PEARL update at the {preset} preset ({device})"):
            res = run_preset_bench(Path(out_dir), preset, quick=quick, device=device, env=env)
        up = res["updates"]
        table = Table(
            title=f"PEARL update, {preset} preset, {env}, {up['device']} "
            f"({up['update_gflop']:.2f} GFLOP a step; results in {res['file']})"
        )
        for col in (
            "threads",
            "steps / s",
            "ms / step",
            "of own shapes' GEMM rate",
            "of a 1024³ GEMM's rate",
            "own shapes / 1024³",
        ):
            table.add_column(col, justify="right")
        for n, r in up["threads"].items():
            table.add_row(
                n,
                f"{r['gradient_steps_per_s']:.1f}",
                f"{r['seconds_per_step'] * 1e3:.2f}",
                f"{r['fraction_of_own_gemm_rate']:.0%}",
                f"{r['fraction_of_square_gemm_rate']:.0%}",
                f"{r['own_over_square']:.0%}",
            )
        console.print(table)
        return
    with console.status(f"benchmarking PEARL updates and collection ({device})"):
        result = run_pearl_bench(Path(out_dir), quick=quick, device=device)
    up, col = result["updates"], result["collection"]
    table = Table(title=f"drat bench on {up['device']} (results in {result['file']})")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_column("target", justify="right")
    table.add_row("gradient steps / s (paper sizes)", f"{up['gradient_steps_per_s']:.2f}", "")
    table.add_row("update GFLOP (analytic)", f"{up['update_gflop']:.1f}", "")
    table.add_row("GEMM rate at the update's shapes", f"{up['gemm_rate_gflops']:.0f} GFLOP/s", "")
    table.add_row("fraction of GEMM rate", f"{up['fraction_of_gemm_rate']:.0%}", "≥ 70%")
    table.add_row(
        f"collection env steps / s ({col['tasks']} tasks)",
        f"{col['env_steps_per_s']:,.0f}",
        "≥ 20,000",
    )
    console.print(table)


# -- estimate --------------------------------------------------------------------------
def _floats(text: str, what: str) -> list[float]:
    from drat_cli.config import ConfigError

    try:
        values = [float(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise ConfigError(
            f"{what} {text!r} is not a comma-separated list of numbers (such as 0,0.1,0.3)."
        ) from None
    if not values:
        raise ConfigError(f"{what} needs at least one number.")
    return values


@main.command("estimate")
@click.option("--env", "env", required=True, help="task family (a settable simulator state)")
@click.option(
    "--target",
    "targets",
    multiple=True,
    required=True,
    help="value target to judge, NAME or NAME,KEY=VALUE,... (repeat for several)",
)
@click.option(
    "--checkpoint",
    type=click.Path(dir_okay=False),
    default=None,
    help="a run's checkpoint: its policy, critic and dynamics model (same family)",
)
@click.option("--pairs", type=int, default=20, show_default=True, help="(source, target) pairs")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--oracle-model", is_flag=True, help="the simulator's own dynamics as p_ψ")
@click.option("--eta", default="0,0.1,0.3", show_default=True, help="critic noise levels η")
@click.option("--mismatch", default="0,1,2,3", show_default=True, help="env.log_scale_limit levels")
@click.option("--preset", default="cpu", show_default=True, help="registry preset")
@click.option("--pi-std", type=float, default=0.1, show_default=True, help="π's action noise")
@click.option("--mu-std", type=float, default=0.3, show_default=True, help="μ's action noise")
@click.option(
    "--trajectories", type=int, default=8, show_default=True, help="μ trajectories per task"
)
@click.option("--k-max", type=int, default=256, show_default=True, help="most rollouts per state")
@click.option("--threads", type=int, default=1, show_default=True, help="torch CPU threads")
@click.option(
    "--workers",
    type=int,
    default=1,
    show_default=True,
    help="processes for the truth's rollouts (reference policies)",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="where estimate.{md,json,png} go [estimates/ENV-sSEED]",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="a config override as `drat train` takes them, e.g. transfer.dynamics_train_steps=500 "
    "(repeat for several)",
)
@click.option("--quiet", is_flag=True, help="no progress display")
@friendly_errors
def estimate_cmd(
    env,
    targets,
    checkpoint,
    pairs,
    seed,
    oracle_model,
    eta,
    mismatch,
    preset,
    pi_std,
    mu_std,
    trajectories,
    k_max,
    threads,
    workers,
    out_dir,
    overrides,
    quiet,
):
    """Judge value targets against the simulator's truth, without training.

    For (source i, target j) pairs of train tasks, sets task j's simulator to the stored
    states of task i's trajectories and averages rollouts of π for Q_j^π and V_j^π; reports
    each target's signed bias, RMSE and RMSE / spread of its critic targets per dynamics
    mismatch and critic noise η (docs/estimate.md).
    """
    from drat_cli.estimate import EstimateSettings, eta_text, plan, run_estimate, write_outputs

    out = Path(out_dir) if out_dir else Path("estimates") / f"{env}-s{seed}"
    settings = EstimateSettings(
        env=env,
        targets=list(targets),
        out=out,
        checkpoint=Path(checkpoint) if checkpoint else None,
        pairs=pairs,
        seed=seed,
        oracle_model=oracle_model,
        etas=_floats(eta, "--eta"),
        mismatch=_floats(mismatch, "--mismatch"),
        preset=preset,
        pi_std=pi_std,
        mu_std=mu_std,
        trajectories=trajectories,
        k_max=k_max,
        threads=threads,
        workers=workers,
        overrides=list(overrides),
    )
    p = plan(settings)
    result = _with_progress(lambda report: run_estimate(p, report), quiet)
    paths = write_outputs(result, out)
    table = Table(title=f"drat estimate · {env} · {result['model']} model · seed {seed}")
    for col in ("mismatch", "η", "target", "bias [95% CI]", "RMSE [95% CI]", "RMSE/spread"):
        table.add_column(col, justify="left" if col == "target" else "right")
    for lv in result["levels"]:
        for r in lv["results"]:
            m = "none" if r["mismatch"] is None else f"{r['mismatch']:g}"
            table.add_row(
                m,
                eta_text(r["eta"]),
                escape(r["target"]),
                f"{r['bias']:.3g} [{r['bias_ci'][0]:.3g}, {r['bias_ci'][1]:.3g}]",
                f"{r['rmse']:.3g} [{r['rmse_ci'][0]:.3g}, {r['rmse_ci'][1]:.3g}]",
                f"{r['rel_rmse']:.3f}",
            )
        table.add_section()
    console.print(table)
    for lv in result["levels"]:
        t = lv["truth"]
        m = "none" if lv["mismatch"] is None else f"{lv['mismatch']:g}"
        console.print(
            f"mismatch {m}: truth K = {t['k']}, SE/spread = {t['q_se_rms_over_spread']:.4f}, "
            f"{t['rollouts']} rollouts in {t['seconds']:.1f} s",
            highlight=False,
        )
    console.print(f"wrote {paths['md']}, {paths['json']}, {paths['png']}", highlight=False)


def _with_progress(work, quiet: bool):
    """Run `work(report)`: a rich progress bar in a terminal, one plain line per step
    otherwise, nothing with --quiet."""
    if quiet:
        return work(lambda what, done, total: None)
    if console.is_terminal:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(
            TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(), console=console
        ) as bar:
            task = bar.add_task("starting", total=1)

            def report(what, done, total):
                bar.update(task, description=escape(what), completed=done, total=max(total, 1))

            return work(report)
    last = {"what": None}

    def plain(what, done, total):
        if what != last["what"]:
            last["what"] = what
            click.echo(what)

    return work(plain)
