"""Per-task Gaussian dynamics models p_ψ^k(s'|s, a) as one batched ensemble (docs/design.md).

Each task k has its own MLP mapping the normalised (s, a) to a diagonal Gaussian over the
normalised state change `(s' − s − out_mean) / out_std`. All members live in stacked weights
`[n_tasks, in, out]` and run with one `torch.baddbmm` per layer, so training or evaluating
every task costs one batched matmul chain, never a Python loop over tasks.

Design choices (documented here because the value targets depend on them):
- Normalisation statistics are *shared by all tasks* (computed over the union of their
  data) and stored as buffers, so they land in checkpoints. A shared affine map has one
  Jacobian for every task, hence the ratio p^j / p^i of two members is the same in the
  normalised and the raw space; per-task statistics would break that.
- Log-densities are reported in the normalised delta space (the space in which DRaE's
  reference N(s'; s', σ) is defined), summed over state dims unless `per_dim=True`.
- Log-std is soft-clamped to [min_logstd, max_logstd] as in PETS (softplus on both sides,
  so gradients do not vanish near the bounds), then hard-clamped: the soft clamp overshoots
  its upper bound by log(1 + e^−(max−min)) (0.011 for the defaults), the hard one removes that.
- `shared=True` replaces the members by one network conditioned on a learned task
  embedding (the paper's Sec. 6 "meta-dynamics" suggestion). It is stored as an ensemble
  of one member, so the same code runs it.
- Per-task data is given either as tensors `[n_tasks, N, dim]` or as sequences of
  `n_tasks` tensors `[N_k, dim]` (N_k may differ and may be 0: such tasks are not trained).
- `device`: the members, their statistics and their Adam state live there; weights are
  drawn on the CPU from the generator first and then moved (so a CPU ensemble is bit for
  bit what it was before devices existed), data given as arrays is moved to it, and every
  random draw of `fit` is made on the CPU and moved.
- Early stopping (`fit(..., heldout=..., patience=...)`) is per member: each keeps the
  parameters of its best NLL on its task's held-out data, copied batched along the member
  dim; the Adam state is shared and left as it is. The generator advances as for the full
  step count whatever the stopping point (unused draws are discarded).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

TaskData = torch.Tensor | np.ndarray | Sequence[Any]
_LOG_2PI = math.log(2.0 * math.pi)


class DynamicsEnsemble(nn.Module):
    """Gaussian MLP per task predicting the normalised state change; trained by NLL."""

    in_mean: torch.Tensor  # buffers: the shared normalisation statistics
    in_std: torch.Tensor
    out_mean: torch.Tensor
    out_std: torch.Tensor

    def __init__(
        self,
        n_tasks: int,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int] = (200, 200),
        min_logstd: float = -5.0,
        max_logstd: float = 0.5,
        shared: bool = False,
        embed_dim: int = 8,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__()
        if min_logstd >= max_logstd:
            raise ValueError(f"min_logstd {min_logstd} must be below max_logstd {max_logstd}")
        self.n_tasks, self.obs_dim, self.action_dim = int(n_tasks), int(obs_dim), int(action_dim)
        self.min_logstd, self.max_logstd = float(min_logstd), float(max_logstd)
        self.shared = bool(shared)
        in_raw = self.obs_dim + self.action_dim
        n_members = 1 if self.shared else self.n_tasks
        sizes = [in_raw + (embed_dim if self.shared else 0), *hidden, 2 * self.obs_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(_uniform((n_members, fan_in, fan_out), bound, generator))
            )
            self.biases.append(nn.Parameter(_uniform((n_members, 1, fan_out), bound, generator)))
        if self.shared:
            self.embedding = nn.Parameter(
                torch.randn(self.n_tasks, embed_dim, generator=generator) * 0.1
            )
        self.register_buffer("in_mean", torch.zeros(in_raw))
        self.register_buffer("in_std", torch.ones(in_raw))
        self.register_buffer("out_mean", torch.zeros(self.obs_dim))
        self.register_buffer("out_std", torch.ones(self.obs_dim))
        # measured or fitted by the transfer component after each fit, for the value
        # targets that read them (plain attributes, not state: refitted every iteration):
        # p_ψ's held-out RMSE `[n_tasks, d]` (`bandwidth: model_rmse`) and the task
        # classifiers (`kernel: classifier`, targets/classifier.py)
        self.heldout_rmse: torch.Tensor | None = None
        self.classifier: Any = None
        self.to(device)  # before the optimiser, which then holds the moved parameters
        self.optimizer = torch.optim.Adam(
            self.parameters(), lr=lr, weight_decay=weight_decay, foreach=True
        )  # foreach: the single-tensor loop's numbers, a few ops instead of a loop of them

    # ----------------------------------------------------------------- networks
    def _soft_clamp(self, raw: torch.Tensor) -> torch.Tensor:
        logstd = self.max_logstd - F.softplus(self.max_logstd - raw)
        logstd = self.min_logstd + F.softplus(logstd - self.min_logstd)
        return logstd.clamp(self.min_logstd, self.max_logstd)

    def _net(self, x: torch.Tensor, members: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised inputs `[P, N, in]` of the tasks `members[P]` → (mean, logstd) `[P, N, d]`."""
        if self.shared:
            emb = self.embedding[members][:, None, :].expand(-1, x.shape[1], -1)
            h = torch.cat([x, emb], dim=-1).reshape(1, -1, x.shape[-1] + emb.shape[-1])
            idx = torch.zeros(1, dtype=torch.long, device=x.device)
        else:
            h, idx = x, members
        # every member in order (the usual case in `fit`): use the stacks as they are, so
        # the backward pass is a plain bmm instead of a scatter into the full stacks
        whole = idx.numel() == self.weights[0].shape[0] and bool(
            torch.equal(idx, torch.arange(idx.numel(), device=idx.device))
        )
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w) if whole else torch.baddbmm(b[idx], h, w[idx])
            if i < last:
                h = F.silu(h)
        h = h.reshape(x.shape[0], x.shape[1], -1)
        mean, raw = h.split(self.obs_dim, dim=-1)
        return mean, self._soft_clamp(raw)

    def _rows(self, task_ids: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Evaluate rows `x[R, in]` each with its own task: group rows by task, one pass."""
        if x.shape[0] == 0:
            empty = x.new_zeros(0, self.obs_dim)
            return empty, empty
        if self.shared:
            mean, logstd = self._net(x[:, None, :], task_ids)
            return mean[:, 0], logstd[:, 0]
        uniq, inv = torch.unique(task_ids, return_inverse=True)
        counts = torch.bincount(inv, minlength=uniq.numel())
        order = torch.argsort(inv, stable=True)
        group = inv[order]
        starts = torch.cumsum(counts, 0) - counts
        pos = torch.arange(x.shape[0], device=x.device) - starts[group]
        buf = x.new_zeros(uniq.numel(), int(counts.max()), x.shape[-1])
        buf[group, pos] = x[order]
        mean_g, logstd_g = self._net(buf, uniq)
        mean = torch.empty(x.shape[0], self.obs_dim, dtype=x.dtype, device=x.device)
        logstd = torch.empty_like(mean)
        mean[order] = mean_g[group, pos]
        logstd[order] = logstd_g[group, pos]
        return mean, logstd

    # ----------------------------------------------------------- normalisation
    def _tensor(self, x: Any) -> torch.Tensor:
        p = self.weights[0]
        return torch.as_tensor(x).to(device=p.device, dtype=p.dtype)

    def _inputs(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return (torch.cat([obs, act], dim=-1) - self.in_mean) / self.in_std

    def _delta(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return (next_obs - obs - self.out_mean) / self.out_std

    def _stack(
        self, obs: TaskData, act: TaskData, next_obs: TaskData
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-task data → padded `[n_tasks, N_max, ·]` tensors plus counts `[n_tasks]`."""
        if isinstance(obs, torch.Tensor | np.ndarray):
            o, a, n = self._tensor(obs), self._tensor(act), self._tensor(next_obs)
            counts = torch.full((o.shape[0],), o.shape[1], dtype=torch.long, device=o.device)
        else:
            counts_list = [int(len(x)) for x in obs]
            n_max = max(counts_list + [1])

            def pad(seq: Sequence[Any], dim: int) -> torch.Tensor:
                out = self.weights[0].new_zeros(len(seq), n_max, dim)
                for k, x in enumerate(seq):  # a copy per task, not compute
                    if len(x):
                        out[k, : len(x)] = self._tensor(x).reshape(len(x), dim)
                return out

            o, a = pad(obs, self.obs_dim), pad(cast(Sequence[Any], act), self.action_dim)
            n = pad(cast(Sequence[Any], next_obs), self.obs_dim)
            counts = torch.tensor(counts_list, dtype=torch.long, device=o.device)
        if o.shape[0] != self.n_tasks:
            raise ValueError(f"expected data for {self.n_tasks} tasks, got {o.shape[0]}")
        return o, a, n, counts

    @torch.no_grad()
    def update_normalizer(self, obs: TaskData, act: TaskData, next_obs: TaskData) -> None:
        """Set the shared input / output statistics from all tasks' data (std < 1e-6 → 1)."""
        o, a, n, counts = self._stack(obs, act, next_obs)
        valid = torch.arange(o.shape[1], device=o.device)[None, :] < counts[:, None]
        x = torch.cat([o, a], dim=-1)[valid]
        d = (n - o)[valid]
        if x.shape[0] == 0:
            return
        for data, mean_buf, std_buf in (
            (x, self.in_mean, self.in_std),
            (d, self.out_mean, self.out_std),
        ):
            std = data.std(dim=0, unbiased=False) if data.shape[0] > 1 else torch.ones_like(data[0])
            mean_buf.copy_(data.mean(dim=0))
            std_buf.copy_(torch.where(std < 1e-6, torch.ones_like(std), std))

    # -------------------------------------------------------------- training
    def fit(
        self,
        obs: TaskData,
        act: TaskData,
        next_obs: TaskData,
        steps: int,
        batch_size: int = 256,
        generator: torch.Generator | None = None,
        update_normalizer: bool = True,
        heldout: tuple[TaskData, TaskData, TaskData] | None = None,
        eval_every: int = 10,
        patience: int = 0,
    ) -> dict[str, float]:
        """Train every task's member on its own data by Gaussian NLL for up to `steps` Adam steps.

        Each step draws `batch_size` transitions per task (uniformly, with replacement) from
        that task's data; tasks without data are left untouched. Returns the mean per-task
        NLL (nats per transition, normalised space) of the first and the last batch, and
        `dynamics/steps` (steps taken), `dynamics/best_step_mean` and
        `dynamics/frac_members_stopped_early` (see below; `steps`, `steps` and 0 without it).

        Early stopping, when `patience > 0` and `heldout` (obs, act, next_obs per task) is
        given: each member's NLL on its task's held-out data is measured before the first
        step, every `eval_every` steps and after the last one (`heldout_nll`, no randomness);
        each member keeps a copy of its parameters at its best held-out NLL so far (a masked
        copy of the stacks along the member dim). Training stops once no member improved for
        `patience` evaluations in a row, or after `steps`; then every member gets its best
        parameters back (the optimiser's state is left as it is). With `shared=True` the one
        member is judged by the mean over tasks. Members without held-out data are not
        judged: they keep their last parameters and never hold training up. The generator
        advances as for all `steps` steps (the draws of the steps not taken are made and
        discarded), so where training stopped never shifts the random streams that follow.
        `dynamics/best_step_mean` is the mean step of the judged members' kept parameters,
        `dynamics/frac_members_stopped_early` the fraction of them kept from before the
        last step taken.
        """
        if update_normalizer:
            self.update_normalizer(obs, act, next_obs)
        o, a, n, counts = self._stack(obs, act, next_obs)
        members = torch.nonzero(counts > 0).flatten()
        if members.numel() == 0 or steps <= 0:
            return {"dynamics/nll_first": float("nan"), "dynamics/nll_last": float("nan")}
        x_all = self._inputs(o[members], a[members])
        y_all = self._delta(o[members], n[members])
        n_k = counts[members].to(x_all.dtype)
        rows = torch.arange(members.numel(), device=o.device)[:, None]
        first = float("nan")
        last: torch.Tensor | None = None  # read once at the end: no device sync per step
        if eval_every < 1:
            raise ValueError(f"eval_every must be >= 1, got {eval_every}")
        best = (
            _BestMembers(self, members, heldout) if patience > 0 and heldout is not None else None
        )
        taken = 0
        with torch.enable_grad():
            for step in range(steps):
                u = torch.rand(members.numel(), batch_size, generator=generator)
                idx = (u.to(o.device) * n_k[:, None]).long().clamp(max=o.shape[1] - 1)
                mean, logstd = self._net(x_all[rows, idx], members)
                nll = _gaussian_nll(y_all[rows, idx], mean, logstd).sum(-1).mean(-1)
                self.optimizer.zero_grad(set_to_none=True)
                nll.sum().backward()
                self.optimizer.step()
                if step == 0:
                    first = float(nll.detach().mean())
                last = nll.detach()
                taken = step + 1
                if best is not None and (taken % eval_every == 0 or taken == steps):
                    if best.evaluate(taken) >= patience:
                        break
        out = {
            "dynamics/nll_first": first,
            "dynamics/nll_last": float("nan") if last is None else float(last.mean()),
        }
        if best is None:
            out.update(
                {
                    "dynamics/steps": float(taken),
                    "dynamics/best_step_mean": float(taken),
                    "dynamics/frac_members_stopped_early": 0.0,
                }
            )
            return out
        for _ in range(steps - taken):  # the draws of the steps not taken, discarded
            torch.rand(members.numel(), batch_size, generator=generator)
        out.update(best.restore(taken))
        return out

    # ------------------------------------------------------------ inference
    def _flat(
        self, task_ids: Any, obs: Any, act: Any
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[int, ...]]:
        obs_t, act_t = self._tensor(obs), self._tensor(act)
        lead = tuple(obs_t.shape[:-1])
        tid = torch.as_tensor(task_ids, device=obs_t.device).long()
        tid = tid.reshape(tid.shape + (1,) * (len(lead) - tid.dim())).expand(lead)
        return (
            tid.reshape(-1),
            obs_t.reshape(-1, self.obs_dim),
            act_t.reshape(-1, self.action_dim),
            lead,
        )

    @torch.no_grad()
    def predict(self, task_ids: Any, obs: Any, act: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of the normalised state change for `obs[B, ..., d]` under `task_ids[B]`."""
        tid, o, a, lead = self._flat(task_ids, obs, act)
        mean, logstd = self._rows(tid, self._inputs(o, a))
        return mean.reshape(*lead, -1), logstd.exp().reshape(*lead, -1)

    @torch.no_grad()
    def predict_all_tasks(
        self, obs: Any, act: Any, max_elements: int = 1 << 24
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of the normalised state change under every task, `[K, ..., d]` each.

        One batched pass over all K members (`obs[..., d]` broadcast to every task), in row
        chunks so that K × rows × (widest layer) stays below `max_elements`.
        """
        obs_t, act_t = self._tensor(obs), self._tensor(act)
        lead = tuple(obs_t.shape[:-1])
        x = self._inputs(obs_t.reshape(-1, self.obs_dim), act_t.reshape(-1, self.action_dim))
        k = self.n_tasks
        width = max(int(w.shape[-1]) for w in self.weights)
        chunk = max(1, max_elements // max(1, k * width))
        members = torch.arange(k, device=x.device)
        means, stds = [], []
        for start in range(0, max(1, x.shape[0]), chunk):
            part = x[start : start + chunk]
            mean, logstd = self._net(part[None].expand(k, -1, -1), members)
            means.append(mean)
            stds.append(logstd.exp())
        return (
            torch.cat(means, dim=1).reshape(k, *lead, self.obs_dim),
            torch.cat(stds, dim=1).reshape(k, *lead, self.obs_dim),
        )

    @torch.no_grad()
    def normalised_delta(self, obs: Any, next_obs: Any) -> torch.Tensor:
        """The transition's normalised state change `(s' − s − out_mean) / out_std`, `[..., d]`."""
        return self._delta(self._tensor(obs), self._tensor(next_obs))

    @torch.no_grad()
    def predict_next_obs(self, task_ids: Any, obs: Any, act: Any) -> torch.Tensor:
        """Mean prediction of s' in raw units (the mean delta mapped back and added to s)."""
        mean, _ = self.predict(task_ids, obs, act)
        return self._tensor(obs) + mean * self.out_std + self.out_mean

    @torch.no_grad()
    def log_prob(
        self, task_ids: Any, obs: Any, act: Any, next_obs: Any, per_dim: bool = False
    ) -> torch.Tensor:
        """log p_ψ^k(s'|s, a) in the normalised delta space, `[B, ...]` (`[B, ..., d]` per_dim).

        `task_ids` is `[B]` (broadcast over the middle dims of `obs[B, ..., d]`) or has the
        shape `obs.shape[:-1]`. Add `out_std.log().sum()` to get the raw-space density.
        """
        tid, o, a, lead = self._flat(task_ids, obs, act)
        y = self._delta(o, self._tensor(next_obs).reshape(-1, self.obs_dim))
        mean, logstd = self._rows(tid, self._inputs(o, a))
        lp = -_gaussian_nll(y, mean, logstd)
        return lp.reshape(*lead, -1) if per_dim else lp.sum(-1).reshape(lead)

    def min_std(self, task_ids: Any = None, obs: Any = None, act: Any = None) -> float:
        """Smallest predicted std (normalised space) over the given inputs and all dims.

        Without inputs, the floor exp(min_logstd), which no prediction can go below. DRaE
        picks σ ≤ this value so that p^j(s') / N(s'; s', σ) ≤ 1 on those inputs.
        """
        if obs is None:
            return math.exp(self.min_logstd)
        _, std = self.predict(task_ids, obs, act)
        std = std[torch.isfinite(std)]  # padded garbage (NaN inputs) must not decide σ
        return float(std.min()) if std.numel() else math.exp(self.min_logstd)

    @torch.no_grad()
    def heldout_nll(self, obs: TaskData, act: TaskData, next_obs: TaskData) -> torch.Tensor:
        """Mean NLL per transition of each task's data under its own member, `[n_tasks]`.

        NaN for tasks without data. Nats per transition in the normalised delta space.
        """
        return self._stacked_nll(*self._stack(obs, act, next_obs))

    @torch.no_grad()
    def heldout_rmse_per_dim(
        self, obs: TaskData, act: TaskData, next_obs: TaskData
    ) -> torch.Tensor:
        """RMSE of each task's predicted mean on its own data, per dimension `[n_tasks, d]`,
        in the normalised delta space (NaN for tasks without data)."""
        o, a, n, counts = self._stack(obs, act, next_obs)
        valid = torch.arange(o.shape[1], device=o.device)[None, :] < counts[:, None]
        tid = torch.arange(self.n_tasks, device=o.device)[:, None].expand_as(valid)
        y = self._delta(o[valid], n[valid])
        mean, _ = self._rows(tid[valid], self._inputs(o[valid], a[valid]))
        sq = torch.zeros(self.n_tasks, self.obs_dim, dtype=y.dtype, device=y.device)
        sq.index_add_(0, tid[valid], (y - mean) ** 2)
        return (sq / counts.to(y.dtype)[:, None]).sqrt()

    @torch.no_grad()
    def _stacked_nll(
        self, o: torch.Tensor, a: torch.Tensor, n: torch.Tensor, counts: torch.Tensor
    ) -> torch.Tensor:
        """`heldout_nll` of data already stacked by `_stack` (early stopping's evaluations)."""
        valid = torch.arange(o.shape[1], device=o.device)[None, :] < counts[:, None]
        tid = torch.arange(self.n_tasks, device=o.device)[:, None].expand_as(valid)
        lp = self.log_prob(tid[valid], o[valid], a[valid], n[valid])
        total = torch.zeros(self.n_tasks, dtype=lp.dtype, device=lp.device).index_add_(
            0, tid[valid], -lp
        )
        return total / counts.to(lp.dtype)  # 0 / 0 = NaN for tasks without data


class _BestMembers:
    """Early stopping's bookkeeping for `DynamicsEnsemble.fit`: per member its best held-out
    NLL so far, the step it was reached at and a copy of its parameters then (batched over
    the member dim of the stacks, no loop over tasks)."""

    def __init__(
        self,
        ens: DynamicsEnsemble,
        trained: torch.Tensor,
        heldout: tuple[TaskData, TaskData, TaskData],
    ) -> None:
        self.ens = ens
        self.held = ens._stack(*heldout)
        device = self.held[0].device
        tasks = torch.zeros(ens.n_tasks, dtype=torch.bool, device=device)
        tasks[trained] = True
        self.tasks = tasks & (self.held[3] > 0)  # trained tasks with held-out data
        # the members judged: each task's own, or the one shared member if any task counts
        self.judged = self.tasks.any()[None] if ens.shared else self.tasks
        self.params: list[torch.Tensor] = [*ens.weights, *ens.biases]
        if ens.shared:
            self.params.append(ens.embedding)
        self.kept = [p.detach().clone() for p in self.params]
        n_members = ens.weights[0].shape[0]
        self.best_nll = torch.full((n_members,), math.inf, device=device)
        self.best_step = torch.zeros(n_members, dtype=torch.long, device=device)
        self.since = 0  # evaluations in a row without any judged member improving
        self.evaluate(0)

    @torch.no_grad()
    def evaluate(self, step: int) -> int:
        """Measure the held-out NLL at `step`, keep the improved members' parameters; returns
        the evaluations in a row without improvement (0 while no member is judged)."""
        nll = self.ens._stacked_nll(*self.held)
        if self.ens.shared:
            value = nll[self.tasks].mean()[None] if bool(self.tasks.any()) else nll[:1]
        else:
            value = nll
        improved = (value < self.best_nll) & self.judged  # NaN never improves
        replace = improved | ~self.judged  # members not judged keep their latest parameters
        for p, kept in zip(self.params, self.kept, strict=True):
            mask = replace.reshape(-1, *([1] * (p.dim() - 1)))
            kept.copy_(torch.where(mask, p.detach(), kept))
        self.best_nll = torch.where(improved, value.to(self.best_nll), self.best_nll)
        self.best_step = torch.where(improved, step, self.best_step)
        self.since = 0 if bool(improved.any()) or not bool(self.judged.any()) else self.since + 1
        return self.since

    @torch.no_grad()
    def restore(self, taken: int) -> dict[str, float]:
        """Give every member its kept parameters; the stopping diagnostics."""
        for p, kept in zip(self.params, self.kept, strict=True):
            p.copy_(kept)
        steps = self.best_step[self.judged].to(torch.float64)
        if steps.numel() == 0:
            mean_step, frac = float(taken), 0.0
        else:
            mean_step, frac = float(steps.mean()), float((steps < taken).to(steps).mean())
        return {
            "dynamics/steps": float(taken),
            "dynamics/best_step_mean": mean_step,
            "dynamics/frac_members_stopped_early": frac,
        }


def _gaussian_nll(y: torch.Tensor, mean: torch.Tensor, logstd: torch.Tensor) -> torch.Tensor:
    return 0.5 * ((y - mean) * torch.exp(-logstd)) ** 2 + logstd + 0.5 * _LOG_2PI


def _uniform(
    shape: tuple[int, ...], bound: float, generator: torch.Generator | None
) -> torch.Tensor:
    return (torch.rand(shape, generator=generator) * 2.0 - 1.0) * bound
