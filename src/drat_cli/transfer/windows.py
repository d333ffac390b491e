"""The iteration's transfer set as tensors, window sampling and window evaluation.

Everything here is vectorised over the meta-batch: windows for all slots are drawn by one
index computation and evaluated by one call of the base's WindowCritic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from drat_cli.api import TransferBatch, TransferWindows, WindowCritic


def windows_per_slot(budget: int, horizon: int) -> list[int]:
    """Lengths of the windows that fill a slot's transferred-row budget exactly.

    ⌈budget / H⌉ windows of H rows, the last one truncated, so every target gets `budget`
    rows per slot whatever its horizon (TD: H = 1, `budget` one-step windows).
    """
    if budget < 0 or horizon < 1:
        raise ValueError(f"need budget >= 0 and horizon >= 1, got {budget}, {horizon}")
    full, rest = divmod(budget, horizon)
    return [horizon] * full + ([rest] if rest else [])


@dataclass
class TransferSet:
    """One iteration's D_j for all train tasks, as tensors `[M, T, ...]` sorted by target."""

    data: dict[str, torch.Tensor]
    length: torch.Tensor  # [M] valid steps per trajectory
    source_task: torch.Tensor  # [M]
    target_task: torch.Tensor  # [M]
    w_d: torch.Tensor  # [M, T] dynamics weights from the value target
    offset: np.ndarray  # [n_tasks] first row of each target task
    count: np.ndarray  # [n_tasks] rows per target task

    @classmethod
    def from_batch(
        cls, batch: TransferBatch, n_tasks: int, w_d: torch.Tensor | None
    ) -> TransferSet:
        order = np.argsort(batch.target_task, kind="stable")
        data = batch.tensors(order)
        target = np.asarray(batch.target_task)[order]
        count = np.bincount(target, minlength=n_tasks)[:n_tasks]
        offset = np.concatenate([[0], np.cumsum(count)[:-1]])
        if w_d is None:
            w = torch.ones(data["reward"].shape)
        else:
            w = torch.as_tensor(w_d, dtype=torch.float32)[torch.from_numpy(order)]
        M, T = data["valid"].shape
        # each step's index in its trajectory (time-dependent critics read it: WindowCritic)
        data["step"] = torch.arange(T, dtype=torch.long).expand(M, T).contiguous()
        return cls(
            data=data,
            length=data["valid"].sum(-1),
            source_task=torch.from_numpy(np.asarray(batch.source_task)[order]),
            target_task=torch.from_numpy(target),
            w_d=w,
            offset=offset,
            count=count,
        )

    def __len__(self) -> int:
        return int(self.length.shape[0])


def sample_windows(
    ts: TransferSet, slot_tasks: np.ndarray, per_slot: int, horizon: int, rng: np.random.Generator
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """`per_slot` windows of `horizon` steps for every meta-batch slot whose task has data.

    Returns the gathered fields `[B, H, ...]`, the slot index of each window `[B]` and the
    window's rows `[B]` in the transfer set. A window starts uniformly where it fits inside
    its trajectory (the whole trajectory when it is shorter than H).
    """
    counts = ts.count[slot_tasks]
    has = np.flatnonzero(counts > 0)
    if len(has) == 0:
        empty = torch.zeros(0, dtype=torch.long)
        return {}, empty, empty
    return _draw(ts, slot_tasks, np.repeat(has, per_slot), horizon, rng)


def sample_budget_windows(
    ts: TransferSet,
    slot_tasks: np.ndarray,
    budget: int,
    horizon: int,
    rng: np.random.Generator,
    starts: str = "steps",
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Windows of `horizon` steps holding exactly `budget` valid steps for every meta-batch
    slot whose task has data (the equal transferred-row budget, docs/design.md).

    A slot first gets ⌈budget / H⌉ windows (`windows_per_slot`: H rows each, the last one
    shorter), so that it never holds more than `budget` rows. `starts`:

    - `steps` (default): a window of length h starts uniformly in [−h + 1, L − 1] of its
      trajectory (L valid steps) and is clipped to it, so every step of the trajectory lies
      in it with the same probability h / (L + h − 1): every step index is equally likely
      to be a transferred row, whatever H. A clipped window holds fewer than h rows; its
      recursion bootstraps from V̄ where it ends. A window at least as long as its
      trajectory is the whole trajectory. For H = 1 the draws are `inside`'s.
    - `inside` (before): a window starts uniformly where it fits inside its trajectory
      (the whole trajectory when it is shorter than H), so steps near either end are
      covered less (at H = 20 and L = 50, steps 40–49 hold 6 % of the rows, not 20 %).

    Padded steps are not rows: a slot still short of its budget draws windows for what is
    missing, until every slot has `budget`. Windows come back grouped by slot, in the order
    drawn. Same returns as `sample_windows`.
    """
    if starts == "steps":
        return _step_windows(ts, slot_tasks, budget, horizon, rng)
    counts = ts.count[slot_tasks]
    need = np.where(counts > 0, int(budget), 0).astype(np.int64)
    parts: list[tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]] = []
    while (need > 0).any():
        needy = np.flatnonzero(need > 0)
        n_win = [len(windows_per_slot(int(n), horizon)) for n in need[needy]]
        slots = np.repeat(needy, n_win)
        win, slots_t, rows_t = _draw(ts, slot_tasks, slots, horizon, rng)
        valid = win["valid"].numpy()
        # valid steps counted in order over each slot's windows (contiguous after repeat)
        flat = np.cumsum(valid.reshape(-1)).reshape(valid.shape)
        before = np.concatenate([[0], flat[:, -1]])[:-1]  # valid steps before window b
        first = np.concatenate([[0], np.cumsum(n_win)[:-1]])  # first window of each slot
        base = np.repeat(before[first], n_win)
        keep = valid & (flat - base[:, None] <= need[slots][:, None])
        win["valid"] = torch.from_numpy(keep)
        got = np.bincount(slots, weights=keep.sum(-1), minlength=len(need)).astype(np.int64)
        stuck = needy[got[needy] == 0]  # no valid step at all (cannot fill): give up there
        need -= got
        need[stuck] = 0
        used = keep.any(-1)
        parts.append(
            ({k: v[torch.from_numpy(used)] for k, v in win.items()}, slots_t[used], rows_t[used])
        )
    if not parts:
        empty = torch.zeros(0, dtype=torch.long)
        return {}, empty, empty
    slots_all = torch.cat([p[1] for p in parts])
    order = torch.from_numpy(np.argsort(slots_all.numpy(), kind="stable"))
    win = {k: torch.cat([p[0][k] for p in parts])[order] for k in parts[0][0]}
    rows_all = torch.cat([p[2] for p in parts])
    return win, slots_all[order], rows_all[order]


def _draw(
    ts: TransferSet,
    slot_tasks: np.ndarray,
    slots: np.ndarray,
    horizon: int,
    rng: np.random.Generator,
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """One window of `horizon` steps for each entry of `slots` (slot indices with data),
    starting uniformly where it fits inside its trajectory (`starts: inside`)."""
    counts = ts.count[slot_tasks]
    pick = np.floor(rng.random(len(slots)) * counts[slots]).astype(np.int64)
    rows = ts.offset[slot_tasks[slots]] + pick
    lengths = ts.length[torch.from_numpy(rows)].numpy()
    span = np.maximum(lengths - horizon, 0)
    start = np.floor(rng.random(len(rows)) * (span + 1)).astype(np.int64)
    return _gather(ts, rows, start, None, horizon), torch.from_numpy(slots), torch.from_numpy(rows)


def _gather(
    ts: TransferSet, rows: np.ndarray, start: np.ndarray, end: np.ndarray | None, horizon: int
) -> dict[str, torch.Tensor]:
    """The windows' fields `[B, H, ...]`: row `rows[b]` from step `start[b]` on; steps from
    `end[b]` on (when given) or past the trajectory are invalid."""
    rows_t = torch.from_numpy(rows)
    steps = torch.from_numpy(start[:, None] + np.arange(horizon)[None, :])
    T = ts.data["valid"].shape[1]
    in_range = steps < T
    if end is not None:
        in_range &= steps < torch.from_numpy(end)[:, None]
    steps_c = steps.clamp_max(T - 1)
    out = {name: t[rows_t[:, None], steps_c] for name, t in ts.data.items()}
    out["valid"] = out["valid"] & in_range
    out["w_d"] = ts.w_d[rows_t[:, None], steps_c]
    return out


def _step_windows(
    ts: TransferSet, slot_tasks: np.ndarray, budget: int, horizon: int, rng: np.random.Generator
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """`sample_budget_windows` with `starts: steps`. A window of length h ≤ H (H, or what
    its slot still misses) covers [max(s, 0), min(s + h, L)) for s uniform in
    [−h + 1, L − 1]: at least one row, never more than the slot misses, so no window is
    cut and each step of the trajectory is in it with probability h / (L + h − 1); a
    window at least as long as its trajectory (h ≥ L) is the whole trajectory (every step,
    probability 1: whole-trajectory recursions stay whole). Rounds of such draws (index
    arithmetic only) fill every slot's budget; one gather follows."""
    counts = ts.count[slot_tasks]
    need = np.where(counts > 0, int(budget), 0).astype(np.int64)
    length = ts.length.numpy()
    drawn: list[tuple[np.ndarray, ...]] = []
    while (need > 0).any():
        needy = np.flatnonzero(need > 0)
        sizes = [windows_per_slot(int(n), horizon) for n in need[needy]]
        slots = np.repeat(needy, [len(w) for w in sizes])
        h = np.concatenate([np.asarray(w, dtype=np.int64) for w in sizes])
        pick = np.floor(rng.random(len(slots)) * counts[slots]).astype(np.int64)
        rows = ts.offset[slot_tasks[slots]] + pick
        L = length[rows]
        first = np.floor(rng.random(len(rows)) * (L + h - 1)).astype(np.int64) - (h - 1)
        start, end = np.maximum(first, 0), np.minimum(first + h, L)
        whole = h >= L  # a window as long as its trajectory is the whole of it
        start, end = np.where(whole, 0, start), np.where(whole, L, end)
        need -= np.bincount(slots, weights=end - start, minlength=len(need)).astype(np.int64)
        drawn.append((slots, rows, start, end))
    if not drawn:
        empty = torch.zeros(0, dtype=torch.long)
        return {}, empty, empty
    slots, rows, start, end = (np.concatenate(x) for x in zip(*drawn, strict=True))
    order = np.argsort(slots, kind="stable")  # grouped by slot, in the order drawn
    slots, rows, start, end = slots[order], rows[order], start[order], end[order]
    win = _gather(ts, rows, start, end, horizon)
    return win, torch.from_numpy(slots), torch.from_numpy(rows)


@torch.no_grad()
def evaluate_windows(
    critic: WindowCritic,
    win: dict[str, torch.Tensor],
    z: torch.Tensor,
    needs_critic: bool,
    source_task: torch.Tensor,
    target_task: torch.Tensor,
) -> TransferWindows:
    """The base's values on the windows, every one under its target task's latent `z[B]`."""
    values = critic.window_values(
        win["obs"],
        win["action"],
        win["pre_tanh_action"],
        win["next_obs"],
        z,
        needs_critic,
        window=win,
    )
    model_next = None
    if "model_next_obs" in win:  # drae-mb, dr2: V̄ at p_ψ^j's predicted next state, same latents
        model_next = critic.window_values(
            win["obs"],
            win["action"],
            win["pre_tanh_action"],
            win["model_next_obs"],
            z,
            False,
            window={**win, "next_obs": win["model_next_obs"]},
        ).v_target_next
    reward_model = None
    model_field = f"model_{critic.reward_field}"  # r̂_j in the critic's reward (dr2)
    if model_field in win:
        reward_model = critic.reward_scale * win[model_field]
    # an on-policy base's data came from the policy itself: ρπ = 1 exactly (WindowCritic)
    log_pi = win["behaviour_logp"] if critic.behaviour_is_policy else values.log_pi
    return TransferWindows(
        reward=critic.reward_scale * win[critic.reward_field],
        done=win["terminal"],
        valid=win["valid"],
        v=values.v,
        q=values.q,
        v_next=values.v_next,
        v_target_next=values.v_target_next,
        log_pi=log_pi,
        behaviour_logp=win["behaviour_logp"],
        w_d=win["w_d"],
        source_task=source_task,
        target_task=target_task,
        v_target_model_next=model_next,
        reward_model_next=reward_model,
    )
