"""A relabeler's TransferBatch, checked where it enters the transfer component.

A batch of the wrong shape, dtype or task ids would otherwise fail far from its cause
(an index error in the window sampler, an empty buffer of a task that does not exist),
after the run directory holds a config and a metadata file. `batch_problems` lists what
is wrong, field by field with the expected and actual shape or value; the component turns
the list into one error naming the plugin, before anything is trained on the batch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# per-step fields and their trailing dimensions (`obs`: the family's obs_dim, ...)
STEP_FIELDS = {
    "obs": "obs_dim",
    "next_obs": "obs_dim",
    "action": "action_dim",
    "pre_tanh_action": "action_dim",
    "state": "state_dim",
    "next_state": "state_dim",
}
SCALAR_STEP_FIELDS = ("reward", "dense_reward", "behaviour_logp")
BOOL_STEP_FIELDS = ("terminal", "valid")
HINDSIGHT = -1  # a target id that means "its own task, with the batch's `goal`"


def _shape(x: Any) -> str:
    return "[" + ", ".join(str(n) for n in np.shape(x)) + "]"


def batch_problems(batch: Any, family: Any, train_ids: Any) -> list[str]:
    """What is wrong with `batch` for `family`, whose train tasks are `train_ids`."""
    problems: list[str] = []
    obs = np.asarray(getattr(batch, "obs", None))
    if obs.ndim != 3:
        return [
            f"obs has shape {_shape(obs)}, expected [M, T, {family.obs_dim}] "
            "(M trajectories of T steps)"
        ]
    m, t = obs.shape[:2]
    # a family without one of these sizes (a test's stand-in) gets its rank checked only
    dims = {k: getattr(family, k, None) for k in ("obs_dim", "action_dim", "state_dim")}
    fields: dict[str, np.ndarray] = {}
    for name, dim in STEP_FIELDS.items():
        x = np.asarray(getattr(batch, name))
        fields[name] = x
        size = dims[dim]
        if x.ndim != 3 or x.shape[:2] != (m, t) or (size is not None and x.shape[2] != size):
            want = f"[{m}, {t}, {size if size is not None else dim}]"
            problems.append(f"{name} has shape {_shape(x)}, expected {want} ({dim})")
        elif not np.issubdtype(x.dtype, np.floating):
            problems.append(f"{name} has dtype {x.dtype}, expected a floating dtype")
    per_step: list[tuple[str, type, str]]
    per_step = [(n, np.floating, "a floating dtype") for n in SCALAR_STEP_FIELDS]
    per_step += [(n, np.bool_, "bool") for n in BOOL_STEP_FIELDS]
    for name, kind, kind_text in per_step:
        x = np.asarray(getattr(batch, name))
        fields[name] = x
        if x.shape != (m, t):
            problems.append(f"{name} has shape {_shape(x)}, expected [{m}, {t}] (one per step)")
        elif not np.issubdtype(x.dtype, kind):
            problems.append(f"{name} has dtype {x.dtype}, expected {kind_text}")
    if problems:
        return problems
    valid = fields["valid"]
    for name in (*STEP_FIELDS, *SCALAR_STEP_FIELDS):
        if name == "behaviour_logp":  # log μ may be −inf where μ is 0; never NaN or +inf
            bad = np.isnan(fields[name][valid]) | np.isposinf(fields[name][valid])
        else:
            bad = ~np.isfinite(fields[name][valid])
        if bad.any():
            problems.append(
                f"{name} holds {int(bad.sum())} non-finite value(s) on valid steps "
                "(NaN or inf reach the losses)"
            )
    ids = np.asarray(train_ids)
    n_tasks = len(family.tasks)
    for name in ("source_task", "target_task"):
        x = np.asarray(getattr(batch, name))
        if x.shape != (m,):
            problems.append(f"{name} has shape {_shape(x)}, expected [{m}] (one id per trajectory)")
        elif not np.issubdtype(x.dtype, np.integer):
            problems.append(f"{name} has dtype {x.dtype}, expected an integer dtype")
    if problems:
        return problems
    source = np.asarray(batch.source_task)
    outside = source[(source < 0) | (source >= n_tasks)]
    if outside.size:
        problems.append(
            f"source_task holds {sorted(set(outside.tolist()))[:5]}, outside the family's "
            f"task ids 0..{n_tasks - 1}"
        )
    target = np.asarray(batch.target_task)
    hindsight = target == HINDSIGHT
    goal = getattr(batch, "goal", None)
    if hindsight.any() and goal is None:
        problems.append("target_task holds -1 (a hindsight episode) but goal is None")
    wrong = target[~hindsight & ~np.isin(target, ids)]
    if wrong.size:
        shown = sorted(set(wrong.tolist()))[:5]
        problems.append(
            f"target_task holds {shown}, which are not train tasks (train_ids: "
            f"{_ids(ids)}); transferred data may go only to train tasks"
        )
    prefix = "(valid steps must be a prefix of each trajectory)"
    if m and not valid[:, 0].all():
        problems.append(f"valid is False at the first step of some trajectory {prefix}")
    elif m and (np.diff(valid.astype(np.int8), axis=1) > 0).any():
        problems.append(f"valid turns True after False inside a trajectory {prefix}")
    return problems


def _ids(ids: np.ndarray) -> str:
    v = sorted(int(i) for i in ids)
    if v and v == list(range(v[0], v[-1] + 1)):
        return f"{v[0]}..{v[-1]}"
    return ", ".join(str(i) for i in v[:10]) + (" ..." if len(v) > 10 else "")


def refusal(plugin: str, problems: list[str]) -> str:
    """One paragraph naming the plugin and every problem."""
    return (
        f"{plugin} returned a TransferBatch drat cannot train on: {'; '.join(problems)}. "
        "Nothing was trained on it; docs/plugins.md describes the fields and their shapes "
        f"(`drat check` runs the same check on a small synthetic store)."
    )
