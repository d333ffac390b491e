"""Throughput of the simulator backends' VecEnvs against a bare `mujoco.mj_step` loop.

    .venv/bin/python bench/bench_backends.py [--quick] [--out bench/results/backends.json]

For each family (hopper-params, point-robot-params), 10 slots run 10 different tasks with
uniform random actions. Each round times one episode block (the family's horizon) per
mode, in rotating order so slow drifts hit every mode alike:

- `bare`: `d.ctrl[:] = ctrl; mj_step(m, d, frame_skip)` over the mujoco VecEnv's own
  models and datas, nothing else;
- `mujoco`, `dm-control`: `VecEnv.step(actions)` (state read-out, batched reward,
  termination and observation included);
- `pearl-collect+BACKEND`: PEARL's real collection loop (`Pearl.collect`, one trajectory on
  each of the 10 tasks: batched 300×3 policy forward with torch's threads, sampling, buffer
  writes, per-slot bookkeeping), reported against `bare+policy`;
- `+policy` variants: the same plus one batched forward of a PEARL-sized policy (MLP 300×3
  on obs + a 5-d latent, tanh) per step, as PEARL's collection does. The policy output is
  computed but the random actions are stepped, so every mode simulates the same physics.
- `bare+pearl-policy`: the bare loop plus PEARL's own policy call per step, exactly as its
  collection makes it (`PearlAgent.act`: the tanh-Gaussian policy's two heads, a sample
  and its log-probability, and the numpy conversions of the three results).

Reported: environment steps per second (slot-steps), and each mode's ratio to `bare`
(to `bare+policy` for the policy variants), from the best (minimum) time per block over
the rounds, which rejects interference from other processes on a shared machine; the
median-based ratio is stored as well. PEARL's collection is reported against both
references (`ratio` to `bare+policy`, `ratio_same_policy` to `bare+pearl-policy`).
Torch runs on `--torch-threads` threads (1).

`--backend mjx` writes bench/results/backends_mjx.json instead, in the same layout: per
family, modes `mujoco@N` and `mjx@N` for N = 10, 100 and 1000 slots (`VecEnv.step` with
uniform random actions on N tasks, `--mjx-steps` batched steps per block, best of the
rounds), each mjx mode's `ratio` to `mujoco@N` and its first call's time (`compile_s`:
tracing and XLA compilation, or a load from JAX's persistent cache) apart from the timed
blocks. jax runs on its default device (a GPU when jax's CUDA plugin is installed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from importlib.metadata import version
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

from drat_cli.backends.dm_control import DmControlBackend
from drat_cli.backends.mujoco import MujocoBackend
from drat_cli.envs.locomotion import HopperParams
from drat_cli.envs.point_mass import PointRobotParams

N_SLOTS = 10
LATENT = 5


def make_policy(obs_dim: int, action_dim: int) -> torch.nn.Module:
    layers: list[torch.nn.Module] = []
    width = obs_dim + LATENT
    for _ in range(3):
        layers += [torch.nn.Linear(width, 300), torch.nn.ReLU()]
        width = 300
    layers.append(torch.nn.Linear(width, 2 * action_dim))
    return torch.nn.Sequential(*layers).eval()


def policy_forward(policy: torch.nn.Module, obs: np.ndarray, z: torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        x = torch.cat([torch.as_tensor(obs, dtype=torch.float32), z], dim=-1)
        mean, _ = policy(x).chunk(2, dim=-1)
        return torch.tanh(mean).numpy().astype(np.float64)


def time_bare(env: Any, fam: Any, ctrl: np.ndarray, policy_args: tuple | None) -> float:
    pairs = list(zip(env.models, env.datas, strict=True))
    step, nstep = mujoco.mj_step, fam.frame_skip
    fixed_obs = np.zeros((N_SLOTS, fam.obs_dim))
    start = time.perf_counter()
    for t in range(ctrl.shape[0]):
        if policy_args is not None:
            policy_forward(*policy_args[:1], fixed_obs, policy_args[1])
        row = ctrl[t]
        for i, (m, d) in enumerate(pairs):
            d.ctrl[:] = row[i]
            step(m, d, nstep)
    return time.perf_counter() - start


def time_bare_pearl_policy(env: Any, fam: Any, ctrl: np.ndarray, base: Any) -> float:
    """The bare loop plus PEARL's policy call as `run_phases` makes it, on fixed inputs."""
    pairs = list(zip(env.models, env.datas, strict=True))
    step, nstep = mujoco.mj_step, fam.frame_skip
    obs = np.zeros((N_SLOTS, fam.obs_dim))
    z = torch.zeros(N_SLOTS, LATENT)
    gen = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for t in range(ctrl.shape[0]):
        with torch.no_grad():
            obs_t = torch.from_numpy(obs.astype(np.float32, copy=False))
            action, pre_tanh, logp = base.agent.act(obs_t, z, False, gen)
        action.numpy(), pre_tanh.numpy(), logp.numpy()
        row = ctrl[t]
        for i, (m, d) in enumerate(pairs):
            d.ctrl[:] = row[i]
            step(m, d, nstep)
    return time.perf_counter() - start


def time_vecenv(env: Any, actions: np.ndarray, obs: np.ndarray, policy_args: tuple | None) -> float:
    start = time.perf_counter()
    for t in range(actions.shape[0]):
        if policy_args is not None:
            policy_forward(policy_args[0], obs, policy_args[1])
        obs = env.step(actions[t]).obs
    return time.perf_counter() - start


def pearl_collector(family: str, backend: str):
    """A PEARL base (paper-size policy) collecting on N_SLOTS tasks with `backend`."""
    from drat_cli.components import build
    from drat_cli.compose import compose

    cfg = compose(
        family,
        "pearl",
        "none",
        "td",
        backend=backend,
        overrides=[f"base.num_tasks_sample={N_SLOTS}", f"env.n_test_tasks={N_SLOTS}", "run.seed=0"],
    )
    return build(cfg).base


def time_pearl_collect(base: Any, horizon: int) -> float:
    """PEARL's own batched collection (`run_phases`): one trajectory on each of N_SLOTS tasks,
    policy forward, buffer writes and all."""
    from drat_cli.bases.pearl.rollout import PRIOR, Phase

    t0 = time.perf_counter()
    steps = base.collect(np.arange(N_SLOTS), [Phase(horizon, PRIOR)])
    elapsed = time.perf_counter() - t0
    assert steps == N_SLOTS * horizon or steps > 0
    return elapsed * N_SLOTS * horizon / steps


def bench_family(cls: type, rounds: int) -> dict[str, Any]:
    fam = cls()
    collectors = {b: pearl_collector(fam.name, b) for b in ("mujoco", "dm-control")}
    envs = {
        "mujoco": MujocoBackend().make(fam, N_SLOTS),
        "dm-control": DmControlBackend().make(fam, N_SLOTS),
    }
    for env in envs.values():
        env.set_tasks(np.arange(N_SLOTS))
    horizon = fam.max_path_length
    policy = make_policy(fam.obs_dim, fam.action_dim)
    z = torch.zeros(N_SLOTS, LATENT)
    modes = [
        "bare",
        "mujoco",
        "dm-control",
        "bare+policy",
        "bare+pearl-policy",
        "mujoco+policy",
        "dm-control+policy",
        "pearl-collect+mujoco",
        "pearl-collect+dm-control",
    ]
    times: dict[str, list[float]] = {m: [] for m in modes}
    for r in range(rounds + 1):  # round 0 warms up and is discarded
        actions = np.random.default_rng(r).uniform(-1, 1, size=(horizon, N_SLOTS, fam.action_dim))
        ctrl = fam.action_to_ctrl(actions)
        for k in range(len(modes)):
            mode = modes[(k + r) % len(modes)]
            if mode.startswith("pearl-collect"):
                elapsed = time_pearl_collect(collectors[mode.split("+")[1]], horizon)
                if r > 0:
                    times[mode].append(elapsed)
                continue
            if mode == "bare+pearl-policy":
                env = envs["mujoco"]
                env.reset(np.random.default_rng(1000 + r))
                elapsed = time_bare_pearl_policy(env, fam, ctrl, collectors["mujoco"])
                if r > 0:
                    times[mode].append(elapsed)
                continue
            backend, _, with_policy = mode.partition("+")
            args = (policy, z) if with_policy else None
            env = envs["mujoco" if backend == "bare" else backend]
            obs, _ = env.reset(np.random.default_rng(1000 + r))
            if backend == "bare":
                elapsed = time_bare(env, fam, ctrl, args)
            else:
                elapsed = time_vecenv(env, actions, obs, args)
            if r > 0:
                times[mode].append(elapsed)
    best = {m: min(v) for m, v in times.items()}
    median = {m: statistics.median(v) for m, v in times.items()}
    out: dict[str, Any] = {"horizon": horizon, "frame_skip": fam.frame_skip, "modes": {}}
    for mode in modes:
        ref = "bare+policy" if "policy" in mode or mode.startswith("pearl") else "bare"
        out["modes"][mode] = {
            "env_steps_per_s": round(N_SLOTS * horizon / best[mode], 1),
            "us_per_batched_step": round(1e6 * best[mode] / horizon, 1),
            "ratio": round(best[ref] / best[mode], 3),
            "ratio_median": round(median[ref] / median[mode], 3),
            "ratio_to": ref,
        }
        if mode.startswith("pearl"):
            same = "bare+pearl-policy"
            out["modes"][mode]["ratio_same_policy"] = round(best[same] / best[mode], 3)
            out["modes"][mode]["ratio_same_policy_median"] = round(median[same] / median[mode], 3)
    out["policy_forward_us"] = round(1e6 * (best["bare+policy"] - best["bare"]) / horizon, 1)
    return out


MJX_SLOTS = (10, 100, 1000)


def time_steps(env: Any, actions: np.ndarray) -> float:
    start = time.perf_counter()
    for a in actions:
        env.step(a)
    return time.perf_counter() - start


def bench_mjx_family(cls: type, rounds: int, n_steps: int, slot_counts: tuple[int, ...]) -> dict:
    """`mujoco@N` and `mjx@N` steps/s; mjx's first call (compile) timed on its own."""
    from drat_cli.backends.mjx import MjxBackend

    fam = cls()
    out: dict[str, Any] = {"horizon": n_steps, "frame_skip": fam.frame_skip, "modes": {}}
    for n in slot_counts:
        tasks = np.arange(n) % len(fam.train_ids)
        envs = {"mujoco": MujocoBackend().make(fam, n)}
        t0 = time.perf_counter()
        envs["mjx"] = MjxBackend().make(fam, n)
        build_s = time.perf_counter() - t0
        for env in envs.values():
            env.set_tasks(tasks)
            env.reset(np.random.default_rng(0))
        first = np.zeros((n, fam.action_dim))
        t0 = time.perf_counter()
        envs["mjx"].step(first)  # the first call traces and compiles (or loads the cache)
        compile_s = time.perf_counter() - t0
        times: dict[str, list[float]] = {"mujoco": [], "mjx": []}
        for r in range(rounds + 1):  # round 0 warms up and is discarded
            actions = np.random.default_rng(r).uniform(-1, 1, size=(n_steps, n, fam.action_dim))
            for name in ("mujoco", "mjx") if r % 2 == 0 else ("mjx", "mujoco"):
                envs[name].reset(np.random.default_rng(1000 + r))
                elapsed = time_steps(envs[name], actions)
                if r > 0:
                    times[name].append(elapsed)
        best = {k: min(v) for k, v in times.items()}
        median = {k: statistics.median(v) for k, v in times.items()}
        for name in ("mujoco", "mjx"):
            row = {
                "env_steps_per_s": round(n * n_steps / best[name], 1),
                "us_per_batched_step": round(1e6 * best[name] / n_steps, 1),
                "ratio": round(best["mujoco"] / best[name], 3),
                "ratio_median": round(median["mujoco"] / median[name], 3),
                "ratio_to": f"mujoco@{n}",
            }
            if name == "mjx":
                row.update({"compile_s": round(compile_s, 1), "build_s": round(build_s, 1)})
            out["modes"][f"{name}@{n}"] = row
            print(
                f"{fam.name:20s} {name + '@' + str(n):12s} {row['env_steps_per_s']:>10.0f} "
                f"steps/s  ratio {row['ratio']:.3f} to mujoco@{n}"
                + (f"  (first call {compile_s:.1f} s)" if name == "mjx" else ""),
                flush=True,
            )
    return out


def mjx_report(args: argparse.Namespace) -> dict[str, Any]:
    import jax

    from drat_cli.perf import cap_xla_threads

    rounds = 2 if args.quick else 5
    slot_counts = MJX_SLOTS[:2] if args.quick else MJX_SLOTS
    command = "bench/bench_backends.py --backend mjx" + (" --quick" if args.quick else "")
    report: dict[str, Any] = {
        "command": command,
        "slots": list(slot_counts),
        "rounds": rounds,
        "machine": machine(),
        "families": {},
    }
    cap_xla_threads(args.torch_threads)  # before jax starts its CPU client
    report["machine"].update(
        {
            "jax": jax.__version__,
            "mujoco_mjx": version("mujoco-mjx"),
            "jax_device": str(jax.devices()[0]),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
        }
    )
    for cls in (HopperParams, PointRobotParams):
        report["families"][cls.name] = bench_mjx_family(cls, rounds, args.mjx_steps, slot_counts)
    return report


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
        "dm_control": version("dm-control"),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="3 rounds instead of 10")
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="[bench/results/backends.json]")
    parser.add_argument(
        "--backend",
        choices=("mujoco", "mjx"),
        default="mujoco",
        help="mjx: mjx against mujoco at 10, 100, 1000 slots (backends_mjx.json)",
    )
    parser.add_argument("--mjx-steps", type=int, default=20, help="batched steps per mjx block")
    args = parser.parse_args()
    torch.set_num_threads(args.torch_threads)
    results = Path(__file__).parent / "results"
    if args.backend == "mjx":
        out = args.out or results / "backends_mjx.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(mjx_report(args), indent=2) + "\n")
        print(f"wrote {out}")
        return
    args.out = args.out or results / "backends.json"
    rounds = 3 if args.quick else 10

    report = {
        "command": "bench/bench_backends.py" + (" --quick" if args.quick else ""),
        "slots": N_SLOTS,
        "rounds": rounds,
        "machine": machine(),
        "families": {},
    }
    for cls in (HopperParams, PointRobotParams):
        report["families"][cls.name] = bench_family(cls, rounds)
        for mode, row in report["families"][cls.name]["modes"].items():
            print(
                f"{cls.name:20s} {mode:18s} {row['env_steps_per_s']:>10.0f} steps/s  "
                f"ratio {row['ratio']:.3f} (median {row['ratio_median']:.3f}) to {row['ratio_to']}"
                + (
                    f"; {row['ratio_same_policy']:.3f} to bare+pearl-policy"
                    if "ratio_same_policy" in row
                    else ""
                )
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
