"""Benchmarks of the PEARL base: gradient-step throughput against this machine's matmul rate,
and environment steps per second during batched collection.

The matmul rate is measured in the same run, on exactly the GEMM shapes the update
executes (forward and backward), and the update's FLOPs are counted analytically from the
layer sizes, so the reported fraction is "how close the update runs to the machine's
own GEMM speed on these shapes". Measurements alternate so machine noise hits both alike.
`device` (`drat bench --device cuda`) puts the networks, and the GEMMs they are measured
against, on that device; collection's simulator stays on the host.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

PAPER = {
    "meta_batch": 16,
    "batch_size": 256,
    "embedding_batch_size": 64,
    "net_size": 300,
    "net_depth": 3,
    "latent_dim": 5,
    "encoder_hidden": [200, 200, 200],
}


@dataclass(frozen=True)
class Gemm:
    m: int
    k: int
    n: int
    batch: int = 1  # bmm batch (the twin Q's two nets)

    @property
    def flops(self) -> int:
        return 2 * self.m * self.k * self.n * self.batch


def mlp_gemms(
    rows: int, sizes: list[int], batch: int, fwd: bool, wgrad: bool, igrad_first: bool, igrad: bool
) -> list[Gemm]:
    """GEMMs of an MLP with layer sizes [in, h1, ..., out] over `rows` inputs."""
    out = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        if fwd:
            out.append(Gemm(rows, a, b, batch))
        if wgrad:
            out.append(Gemm(a, rows, b, batch))
        if igrad and (i > 0 or igrad_first):
            out.append(Gemm(rows, b, a, batch))
    return out


def pearl_update_gemms(
    obs_dim: int, action_dim: int, cfg: dict[str, Any], context_dim: int | None = None
) -> list[Gemm]:
    """Every GEMM of one PearlLearner.update, from the layer sizes (see learner.py);
    `context_dim` defaults to (s, a, r) transitions."""
    n = cfg["meta_batch"] * cfg["batch_size"]
    nc = cfg["meta_batch"] * cfg["embedding_batch_size"]
    lat, h, depth = cfg["latent_dim"], cfg["net_size"], cfg["net_depth"]
    ctx = obs_dim + action_dim + 1 if context_dim is None else context_dim
    hidden = [h] * depth
    g: list[Gemm] = []
    # encoder: forward and backward (weights, inputs of all but the first layer)
    g += mlp_gemms(nc, [ctx, *cfg["encoder_hidden"], 2 * lat], 1, True, True, False, True)
    # policy trunk + mean head, plus the log-std head
    pol = [obs_dim + lat, *hidden]
    g += mlp_gemms(n, pol, 1, True, True, False, True)
    for _ in range(2):
        g += mlp_gemms(n, [h, action_dim], 1, True, True, False, True)
    q_sizes = [obs_dim + action_dim + lat, *hidden, 1]
    # twin Q on the batch: forward, weight grads, input grads down to z (encoder gradient)
    g += mlp_gemms(n, q_sizes, 2, True, True, True, True)
    # target V forward only
    v_sizes = [obs_dim + lat, *hidden, 1]
    g += mlp_gemms(n, v_sizes, 1, True, False, False, False)
    # V forward and backward
    g += mlp_gemms(n, v_sizes, 1, True, True, False, True)
    # twin Q on the policy's actions: forward and input grads only (weights frozen)
    g += mlp_gemms(n, q_sizes, 2, True, False, True, True)
    return g


def synchronize(device: torch.device) -> None:
    """Wait for queued GPU work, so that wall-clock timings include it (no-op on CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def seconds_per_step(base: Any, steps: int, device: torch.device) -> float:
    """Wall seconds per `base.gradient_step()`, over `steps` back-to-back steps."""
    synchronize(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        base.gradient_step()
    synchronize(device)
    return (time.perf_counter() - t0) / steps


def gemm_rate(gemms: list[Gemm], repeats: int = 3, device: str | torch.device = "cpu") -> float:
    """FLOP/s of executing these GEMM shapes back to back."""
    dev = torch.device(device)
    mats = []
    for gm in gemms:
        lead = () if gm.batch == 1 else (gm.batch,)
        mats.append(
            (
                torch.randn(*lead, gm.m, gm.k, device=dev),
                torch.randn(*lead, gm.k, gm.n, device=dev),
                torch.empty(*lead, gm.m, gm.n, device=dev),
            )
        )
    flops = sum(gm.flops for gm in gemms)
    for a, b, c in mats:  # warm-up
        torch.matmul(a, b, out=c)
    synchronize(dev)
    t0 = time.perf_counter()
    for _ in range(repeats):
        for a, b, c in mats:
            torch.matmul(a, b, out=c)
    synchronize(dev)
    return flops * repeats / (time.perf_counter() - t0)


def square_gemm_rate(n: int = 1024, repeats: int = 3, device: str | torch.device = "cpu") -> float:
    """FLOP/s of an n × n × n float32 GEMM: what this machine's matrix units do on a GEMM
    large enough that its overhead and memory traffic no longer count."""
    return gemm_rate([Gemm(n, n, n)], repeats=repeats, device=device)


def build_pearl(env: str, overrides: dict[str, Any], seed: int = 0, device: str = "cpu"):
    from drat_cli.components import build
    from drat_cli.compose import compose

    dotlist = [
        f"base.{k}={json.dumps(v) if isinstance(v, list) else v}" for k, v in overrides.items()
    ]
    run = [f"run.seed={seed}", f"run.device={device}"]
    cfg = compose(env, "pearl", "none", "td", overrides=[*dotlist, *run])
    return cfg, build(cfg)


def bench_updates(
    threads: int = 2, rounds: int = 5, steps_per_round: int = 10, device: str = "cpu"
) -> dict[str, Any]:
    """Gradient steps per second at the paper sizes on point-robot, and the GEMM fraction."""
    torch.set_num_threads(threads)
    cfg, comps = build_pearl("point-robot", {**PAPER, "num_initial_steps": 200}, device=device)
    base = comps.base
    dev = base.device
    base.initial_collection()
    fam = comps.family
    gemms = pearl_update_gemms(fam.obs_dim, fam.action_dim, PAPER)
    flops = sum(g.flops for g in gemms)
    for _ in range(3):
        base.gradient_step()
    step_times, rates = [], []
    for _ in range(rounds):
        step_times.append(seconds_per_step(base, steps_per_round, dev))
        rates.append(gemm_rate(gemms, device=dev))
    step = statistics.median(step_times)
    rate = statistics.median(rates)
    achieved = flops / step
    return {
        "sizes": PAPER,
        "device": str(dev),
        "threads": threads,
        "gradient_steps_per_s": 1.0 / step,
        "seconds_per_step": step,
        "update_gflop": flops / 1e9,
        "achieved_gflops": achieved / 1e9,
        "gemm_rate_gflops": rate / 1e9,
        "fraction_of_gemm_rate": achieved / rate,
        "per_round": {"seconds_per_step": step_times, "gemm_gflops": [r / 1e9 for r in rates]},
        "target_fraction": 0.70,
    }


def bench_collection(
    n_tasks: int = 16,
    steps_per_task: int = 2000,
    rounds: int = 3,
    threads: int = 2,
    device: str = "cpu",
) -> dict[str, Any]:
    """Env steps per second of batched collection (one policy forward for all tasks)."""
    from drat_cli.bases.pearl.rollout import PRIOR, Phase

    torch.set_num_threads(threads)
    overrides = {**PAPER, "num_tasks_sample": n_tasks}
    cfg, comps = build_pearl("point-robot", overrides, device=device)
    base = comps.base
    tasks = comps.family.train_ids[:n_tasks]
    rates = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        steps = base.collect(tasks, [Phase(steps_per_task, PRIOR)])
        rates.append(steps / (time.perf_counter() - t0))
    return {
        "env": "point-robot",
        "tasks": n_tasks,
        "net_size": PAPER["net_size"],
        "env_steps_per_s": statistics.median(rates),
        "per_round": rates,
        "reference_env_steps_per_s": "2.8-4.6 thousand (oyster, one forward per task per step)",
        "target_env_steps_per_s": 20000,
    }


PRESETS = ("cpu", "quick", "paper")
PRESET_ENV = "point-robot-goal-params-sparse"  # the family docs/results.md compares on
SIZE_KEYS = tuple(PAPER)


def bench_preset_updates(
    preset: str,
    env: str = PRESET_ENV,
    threads: tuple[int, ...] = (1, 2),
    rounds: int = 5,
    steps_per_round: int = 10,
    device: str = "cpu",
) -> dict[str, Any]:
    """The PEARL update at `preset`'s sizes on `env`, for each thread count: gradient steps
    per second and two fractions of this machine's GEMM rate, both measured in this run.

    - `fraction_of_own_gemm_rate`: the update's FLOPs per second over the rate of its own
      GEMM shapes run back to back (how much of a step is anything but its GEMMs);
    - `fraction_of_square_gemm_rate`: the same FLOPs per second over a 1024³ GEMM's rate
      (how much of what the matrix units do on large GEMMs the update reaches; small shapes
      run slower than large ones even with no overhead at all).

    Their ratio, `own_over_square`, is how fast the update's shapes run next to a large GEMM.
    Steps, the shapes' GEMMs and the square GEMM alternate round by round, so that noise
    of a shared machine hits them alike; medians over rounds.
    """
    from drat_cli.bases.pearl.base import Pearl
    from drat_cli.components import build
    from drat_cli.compose import compose

    run = ["run.seed=0", f"run.device={device}", "base.num_initial_steps=200"]
    cfg = compose(env, "pearl", "none", "td", preset=preset, overrides=run)
    base = build(cfg).base
    assert isinstance(base, Pearl)  # composed with base pearl
    dev = base.device
    sizes = {k: cfg.base[k] for k in SIZE_KEYS}
    sizes = {k: list(v) if k == "encoder_hidden" else int(v) for k, v in sizes.items()}
    fam = base.family
    gemms = pearl_update_gemms(fam.obs_dim, fam.action_dim, sizes, base.agent.context_dim)
    flops = sum(g.flops for g in gemms)
    base.initial_collection()
    before = torch.get_num_threads()
    per_threads: dict[str, Any] = {}
    try:
        for n_threads in threads:
            torch.set_num_threads(n_threads)
            for _ in range(3):
                base.gradient_step()
            steps, own, square = [], [], []
            for _ in range(rounds):
                steps.append(seconds_per_step(base, steps_per_round, dev))
                own.append(gemm_rate(gemms, device=dev))
                square.append(square_gemm_rate(device=dev))
            step, own_rate, square_rate = (statistics.median(x) for x in (steps, own, square))
            achieved = flops / step
            per_threads[str(n_threads)] = {
                "gradient_steps_per_s": 1.0 / step,
                "seconds_per_step": step,
                "achieved_gflops": achieved / 1e9,
                "own_gemm_rate_gflops": own_rate / 1e9,
                "square_gemm_rate_gflops": square_rate / 1e9,
                "fraction_of_own_gemm_rate": achieved / own_rate,
                "fraction_of_square_gemm_rate": achieved / square_rate,
                "own_over_square": own_rate / square_rate,
                "per_round": {
                    "seconds_per_step": steps,
                    "own_gemm_gflops": [r / 1e9 for r in own],
                    "square_gemm_gflops": [r / 1e9 for r in square],
                },
            }
    finally:
        torch.set_num_threads(before)
    return {
        "preset": preset,
        "env": env,
        "sizes": sizes,
        "context_dim": base.agent.context_dim,
        "device": str(dev),
        "update_gflop": flops / 1e9,
        "gemms_per_update": len(gemms),
        "square_gemm": 1024,
        "threads": per_threads,
    }


def run_preset_bench(
    out_dir: Path, preset: str, quick: bool = False, device: str = "cpu", env: str = PRESET_ENV
) -> dict[str, Any]:
    """pearl_<preset>.json (cpu) or pearl_<preset>_<device>.json in `out_dir`."""
    from drat_cli.config import ConfigError
    from drat_cli.device import resolve_device
    from drat_cli.perf import tune_allocator

    if preset not in PRESETS:
        raise ConfigError(f"--preset must be one of {', '.join(PRESETS)}, got {preset!r}.")
    tune_allocator()
    try:
        dev = resolve_device(device)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    result: dict[str, Any] = {
        "machine": machine_info(dev),
        "quick": quick,
        "updates": bench_preset_updates(
            preset,
            env,
            rounds=2 if quick else 7,
            steps_per_round=3 if quick else 10,
            device=dev.type,
        ),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    name = f"pearl_{preset}.json" if dev.type == "cpu" else f"pearl_{preset}_{dev.type}.json"
    (out_dir / name).write_text(json.dumps(result, indent=2) + "\n")
    result["file"] = str(out_dir / name)
    return result


def machine_info(dev: torch.device) -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "device": str(dev),
        "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None,
    }


def run_pearl_bench(out_dir: Path, quick: bool = False, device: str = "cpu") -> dict[str, Any]:
    """pearl.json (cpu) or pearl_<device>.json: the CPU figures are never overwritten by
    another device's."""
    from drat_cli.config import ConfigError
    from drat_cli.device import resolve_device
    from drat_cli.perf import tune_allocator

    tune_allocator()
    try:
        dev = resolve_device(device)
    except ValueError as exc:  # cuda where torch sees none: exit code 2, not a traceback
        raise ConfigError(str(exc)) from None
    rounds = 2 if quick else 5
    result: dict[str, Any] = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "torch": torch.__version__,
            "device": str(dev),
            "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None,
        },
        "updates": bench_updates(
            rounds=rounds, steps_per_round=3 if quick else 10, device=dev.type
        ),
        "collection": bench_collection(
            steps_per_task=400 if quick else 2000, rounds=2 if quick else 3, device=dev.type
        ),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    name = "pearl.json" if dev.type == "cpu" else f"pearl_{dev.type}.json"
    (out_dir / name).write_text(json.dumps(result, indent=2) + "\n")
    result["file"] = str(out_dir / name)
    return result


# DRaT's cost over the relabelling it adds to (docs/benchmarks.md, "DRaT's cost over AIR")
OVERHEAD_METHODS = ("air", "drat")


def overhead_config(
    env: str,
    method: str,
    train_steps: int | None,
    overrides: tuple[str, ...] = (),
    preset: str | None = "cpu",
) -> Any:
    """The run config the overhead benchmark builds `method` from: the preset's settings and
    the method's own `settings` (e.g. `drat`'s dr2 trace), `train_steps` gradient steps per
    iteration where given, 400 initial steps, seed 0, then `overrides`."""
    from drat_cli.compose import compose
    from drat_cli.methods import method_plugins

    rel, tgt = method_plugins(method, env)
    fixed = ["base.num_initial_steps=400"]
    if train_steps is not None:
        fixed.append(f"base.num_train_steps_per_itr={train_steps}")
    return compose(
        env,
        "pearl",
        rel,
        tgt,
        preset=preset,
        method=method,
        overrides=[*fixed, "run.seed=0", *overrides],
    )


def warm_overhead_agents(
    env: str,
    train_steps: int | None,
    overrides: tuple[str, ...] = (),
    methods: tuple[str, ...] = OVERHEAD_METHODS,
    preset: str | None = "cpu",
) -> dict[str, Any]:
    """PEARL bases of `methods` on `env` (`overhead_config`), each past its initial
    collection and first iteration, so that what is timed next is a steady iteration. The
    methods share the preset's transfer budget (`transfer.batch_size`), so the rows they
    transfer cost both alike."""
    from drat_cli.components import build

    agents = {}
    for method in methods:
        base = build(overhead_config(env, method, train_steps, overrides, preset)).base
        base.initial_collection()
        base.train_iteration(0)
        agents[method] = base
    return agents


def bench_overhead(
    envs: tuple[str, ...] = ("point-robot-goal-params-sparse", "hopper-params"),
    rounds: int = 4,
    train_steps: int | None = None,
    threads: int = 1,
    methods: tuple[str, ...] = OVERHEAD_METHODS,
    preset: str | None = "cpu",
) -> dict[str, Any]:
    """Seconds per training iteration of `methods[1]` vs `methods[0]` at the same settings.

    Both agents are built in this process, warmed up (initial collection and one iteration),
    then timed iteration by iteration, alternating, so drift and noise hit both alike. An
    iteration is everything the method does: collection, relabelling, the dynamics model,
    ρ_l, and the preset's gradient steps (or `train_steps`).
    """
    from drat_cli.methods import method_plugins

    torch.set_num_threads(threads)
    ref, new = methods
    out: dict[str, Any] = {
        "preset": preset,
        "threads": threads,
        "train_steps_per_iteration": train_steps or "the preset's",
        "methods": list(methods),
        "envs": {},
    }
    for env in envs:
        agents = warm_overhead_agents(env, train_steps, methods=methods, preset=preset)
        times: dict[str, list[float]] = {m: [] for m in methods}
        for r in range(rounds):
            for method in methods if r % 2 == 0 else methods[::-1]:
                t0 = time.perf_counter()
                agents[method].train_iteration(r + 1)
                times[method].append(time.perf_counter() - t0)
        a, b = statistics.median(times[ref]), statistics.median(times[new])
        out["envs"][env] = {
            f"{ref}_s_per_iteration": a,
            f"{new}_s_per_iteration": b,
            "ratio": b / a,
            "per_round": times,
            "plugins": {m: list(method_plugins(m, env)) for m in methods},
        }
    out["target_ratio"] = 1.15
    return out


def run_overhead_bench(out_dir: Path, quick: bool = False) -> dict[str, Any]:
    from drat_cli.perf import tune_allocator

    tune_allocator()
    result = bench_overhead(rounds=2 if quick else 5, train_steps=30 if quick else None)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "overhead.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
