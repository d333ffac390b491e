"""Bytes per stored transition, the real allocation of a short run, and the projected peak
memory of every family's `paper` preset.

    .venv/bin/python bench/memory.py [--out bench/results/memory.json]

For each family: a short `drat` run (smoke preset: initial collection and 2 iterations) is
built and run, and the bytes its replay and encoder buffers really allocate (every storage
tensor's `nbytes`) are compared with the model `rows × capacity × bytes per transition`;
the two must agree exactly. The same model then projects the `paper` preset: the most any
train task stores (initial collection, then Binomial(iterations, num_tasks_sample / n_train)
collections of whole trajectories, at its 1 − 0.001 / n_train quantile, so that no task
exceeds it with probability 0.999), the capacity the buffers grow to, the transient of the
last growth (one field's old copy), the relabeler's transient (the window of `cache_size`
trajectories gathered, AIR's return matrix), the encoder buffers' episode ids (they are
an index into the replay buffers) and the networks with their optimisers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import binom

from drat_cli.buffers import GROWTH, INITIAL_CAPACITY, TaskBuffers, transition_fields
from drat_cli.components import build
from drat_cli.compose import compose
from drat_cli.methods import method_plugins

FAMILIES = (
    "point-robot",
    "sparse-point-robot",
    "point-robot-params",
    "point-robot-goal-params-sparse",
    "hopper-params",
    "walker-params",
    "ant-goal-params-sparse",
    "humanoid-goal-params-sparse",
    "dmc-walker-walk-params",
    "dmc-cheetah-run-params",
)
LIMIT = 24e9  # bytes: the 24 GB machine of docs/benchmarks.md, "Memory"
WINDOW = 500  # the relabelers' cache_size default


def bytes_per_transition(obs_dim: int, state_dim: int, action_dim: int) -> int:
    total = 0
    for shape, dtype in transition_fields(obs_dim, state_dim, action_dim).values():
        total += int(np.prod(shape, dtype=np.int64)) * torch.empty((), dtype=dtype).element_size()
    return total


def largest_field(obs_dim: int, state_dim: int, action_dim: int) -> int:
    sizes = [
        int(np.prod(shape, dtype=np.int64)) * torch.empty((), dtype=dtype).element_size()
        for shape, dtype in transition_fields(obs_dim, state_dim, action_dim).values()
    ]
    return max(sizes)


def capacity_for(n: int, max_size: int) -> tuple[int, int]:
    """The capacity TaskBuffers grows to for `n` transitions, and the one before it."""
    cap, prev = min(INITIAL_CAPACITY, max_size), 0
    while cap < n and cap < max_size:
        prev, cap = cap, min(-(-int(GROWTH * cap) // INITIAL_CAPACITY) * INITIAL_CAPACITY, max_size)
    return cap, prev


def allocated(buffers: TaskBuffers) -> int:
    return sum(t.nbytes for t in buffers.data.values())


def short_run(env: str) -> dict[str, Any]:
    relabel, target = method_plugins("drat", env)
    cfg = compose(env, "pearl", relabel, target, preset="smoke", overrides=["run.seed=0"])
    base = build(cfg).base
    base.initial_collection()
    for it in range(2):
        base.train_iteration(it)
    fam = base.family
    bpt = bytes_per_transition(fam.obs_dim, fam.state_dim, fam.action_dim)
    buf = base.replay  # the one store: the encoder buffers are episode ids into it
    model = buf.n_rows * buf.capacity * bpt
    real = allocated(buf)
    assert real == model, (env, real, model)
    return {
        "replay": {
            "rows": buf.n_rows,
            "capacity": buf.capacity,
            "stored_max": int(buf.size.max()),
            "allocated_bytes": real,
            "model_bytes": model,
        }
    }


def paper_projection(env: str) -> dict[str, Any]:
    relabel, target = method_plugins("drat", env)
    cfg = compose(env, "pearl", relabel, target, preset="paper")
    comps = build(cfg)
    fam, base, c = comps.family, comps.base, cfg.base
    T = int(fam.max_path_length)
    n_train = len(fam.train_ids)
    bpt = bytes_per_transition(fam.obs_dim, fam.state_dim, fam.action_dim)
    over = T - 1  # a phase collects whole trajectories: it may overshoot by one
    initial = int(c.num_initial_steps) + over
    phases = [
        int(c.num_steps_prior),
        int(c.num_steps_posterior),
        int(c.num_extra_rl_steps_posterior),
    ]
    per_visit = sum(s + over for s in phases if s > 0)
    to_encoder = sum(s + over for s in phases[:2] if s > 0)
    iters = int(cfg.run.iterations)
    p = min(int(c.num_tasks_sample), n_train) / n_train
    visits = int(binom.ppf(1.0 - 0.001 / n_train, iters, p))
    max_size = int(c.replay_buffer_size)
    stored = min(initial + visits * per_visit, max_size)
    cap, prev = capacity_for(stored, max_size)
    replay = n_train * cap * bpt
    encoder = 16 * n_train * -(-max(initial, to_encoder) // T)  # episode ids and lengths
    growth = n_train * prev * largest_field(fam.obs_dim, fam.state_dim, fam.action_dim)
    # the window gathered (torch gather + numpy copy + the TransferBatch's float32 tensors)
    # and AIR's return matrix [K, N + M, T] with its masked copy
    select = 3 * WINDOW * T * bpt + 2 * n_train * (n_train + WINDOW) * T * 8
    nets = sum(p.numel() for p in base.agent.parameters()) * 4 * 4  # weights, grads, Adam
    dyn = base.transfer.dynamics
    if dyn is not None:
        nets += sum(p.numel() for p in dyn.parameters()) * 4 * 4
    peak = replay + encoder + max(growth, select) + nets
    # the typical run: a task collected on its expected number of times, no overshoot
    steps_per_visit = sum(s for s in phases if s > 0)
    typical_stored = min(int(c.num_initial_steps) + round(iters * p) * steps_per_visit, max_size)
    t_cap, t_prev = capacity_for(typical_stored, max_size)
    typical = (
        n_train * t_cap * bpt
        + encoder
        + nets
        + max(select, n_train * t_prev * largest_field(fam.obs_dim, fam.state_dim, fam.action_dim))
    )
    return {
        "obs_dim": fam.obs_dim,
        "state_dim": fam.state_dim,
        "action_dim": fam.action_dim,
        "bytes_per_transition": bpt,
        "train_tasks": n_train,
        "test_tasks": len(fam.test_ids),
        "most_stored_per_task": stored,
        "replay_capacity": cap,
        "replay_bytes": replay,
        "encoder_bytes": encoder,
        "growth_transient_bytes": growth,
        "select_transient_bytes": select,
        "network_bytes": nets,
        "peak_bytes": peak,
        "fits_24GB": peak <= LIMIT,
        "typical_stored_per_task": typical_stored,
        "typical_peak_bytes": typical,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "memory.json"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    report: dict[str, Any] = {"command": "bench/memory.py", "limit_bytes": LIMIT, "families": {}}
    for env in FAMILIES:
        row = {"short_run": short_run(env), "paper": paper_projection(env)}
        report["families"][env] = row
        pp = row["paper"]
        print(
            f"{env:32s} {pp['bytes_per_transition']:6d} B/transition  "
            f"short run {row['short_run']['replay']['allocated_bytes'] / 1e6:8.1f} MB (= model)  "
            f"paper peak {pp['peak_bytes'] / 1e9:6.2f} GB "
            f"(typical {pp['typical_peak_bytes'] / 1e9:5.2f})"
            f"  fits 24 GB: {pp['fits_24GB']}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
