"""The `classifier` dynamics ratio: DARC-style task classifiers (docs/design.md, "Dynamics
ratios with mean one").

Two small MLPs classify which train task a transition came from, one on (s, a, s') and one
on (s, a). Trained on balanced batches (the same number of transitions from every task with
data), their logits ℓ estimate log p_k(x) up to a constant shared by the tasks, so

    log w_d = [ℓ_sas(j) − ℓ_sas(i)] − [ℓ_sa(j) − ℓ_sa(i)]
            ≈ log p_j(s, a, s') / p_i(s, a, s') − log p_j(s, a) / p_i(s, a)
            = log p_j(s' | s, a) / p_i(s' | s, a),

the importance weight of s' that Eq. 5 wants, which averages one under task i's transitions.
It is clipped to [−max_log_w, max_log_w]. Inputs are [s, a, s' − s] (and [s, a]),
normalised with the training data's mean and std; N(0, noise²) is added to the normalised
inputs in training, which smooths both laws by the same kernel and keeps the ratio finite on
deterministic dynamics. The classifiers are refitted from fresh weights every iteration
(drawn from the run's torch generator, so a run stays a function of its seed) and stopped
early on the held-out split (the newest 10 % of each task's data, as p_ψ's): each keeps the
parameters of its best held-out cross-entropy. Nothing is checkpointed: the next iteration
refits before any weight is computed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F


def _mlp(n_in: int, hidden: Sequence[int], n_out: int, generator: torch.Generator) -> nn.Sequential:
    layers: list[nn.Module] = []
    sizes = [n_in, *[int(h) for h in hidden], n_out]
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        lin = nn.Linear(a, b)
        bound = 1.0 / math.sqrt(a)
        with torch.no_grad():  # drawn from the run's generator, not torch's global one
            lin.weight.copy_((torch.rand((b, a), generator=generator) * 2 - 1) * bound)
            lin.bias.copy_((torch.rand((b,), generator=generator) * 2 - 1) * bound)
        layers.append(lin)
        if i < len(sizes) - 2:
            layers.append(nn.SiLU())
    return nn.Sequential(*layers)


class TransitionClassifier:
    """p(task | s, a, s') and p(task | s, a) over `n_tasks` train tasks; see the module."""

    def __init__(
        self,
        n_tasks: int,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int] = (64, 64),
        noise: float = 0.1,
        max_log_w: float = 3.0,
        device: torch.device | str = "cpu",
    ) -> None:
        self.n_tasks, self.obs_dim, self.action_dim = int(n_tasks), int(obs_dim), int(action_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.noise, self.max_log_w = float(noise), float(max_log_w)
        self.device = torch.device(device)
        n_sas = 2 * self.obs_dim + self.action_dim
        self.mean = torch.zeros(n_sas, device=self.device)
        self.std = torch.ones(n_sas, device=self.device)
        self.sas: nn.Sequential | None = None
        self.sa: nn.Sequential | None = None

    def _features(self, obs: Any, act: Any, next_obs: Any) -> torch.Tensor:
        o = torch.as_tensor(obs, dtype=torch.float32).to(self.device)
        a = torch.as_tensor(act, dtype=torch.float32).to(self.device)
        n = torch.as_tensor(next_obs, dtype=torch.float32).to(self.device)
        return torch.cat([o, a, n - o], dim=-1)

    def _logits(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits of both classifiers `[N, K]` at normalised features `x[N, 2d + m]`."""
        assert self.sas is not None and self.sa is not None, "fit the classifier first"
        return self.sas(x), self.sa(x[:, : self.obs_dim + self.action_dim])

    def fit(
        self,
        obs: Sequence[Any],
        act: Sequence[Any],
        next_obs: Sequence[Any],
        generator: torch.Generator,
        heldout: tuple[Sequence[Any], Sequence[Any], Sequence[Any]] | None = None,
        steps: int = 1000,
        batch_size: int = 128,
        lr: float = 1e-3,
        eval_every: int = 25,
        patience: int = 4,
    ) -> dict[str, float]:
        """Fit both classifiers from fresh weights on per-task data (sequences of `n_tasks`
        arrays `[N_k, ·]`, N_k may be 0); returns `classifier_steps`, `classifier_heldout_ce`
        (nats, mean of the two classifiers' balanced held-out cross-entropies, NaN without a
        held-out split) and `classifier_heldout_acc` (the (s, a, s') classifier's accuracy)."""
        feats = [self._features(o, a, n) for o, a, n in zip(obs, act, next_obs, strict=True)]
        if len(feats) != self.n_tasks:
            raise ValueError(f"expected data for {self.n_tasks} tasks, got {len(feats)}")
        tasks = [k for k, f in enumerate(feats) if f.shape[0] > 0]
        n_sas = 2 * self.obs_dim + self.action_dim
        self.sas = _mlp(n_sas, self.hidden, self.n_tasks, generator).to(self.device)
        self.sa = _mlp(self.obs_dim + self.action_dim, self.hidden, self.n_tasks, generator).to(
            self.device
        )
        if not tasks:
            return {"classifier_steps": 0.0, "classifier_heldout_ce": math.nan}
        every = torch.cat([feats[k] for k in tasks])
        if every.shape[0] > 1:
            std = every.std(dim=0, unbiased=False)
        else:
            std = torch.ones(n_sas, device=self.device)
        self.mean = every.mean(dim=0)
        self.std = torch.where(std < 1e-6, torch.ones_like(std), std)
        data = [(feats[k] - self.mean) / self.std for k in tasks]
        labels = torch.tensor(tasks, device=self.device).repeat_interleave(batch_size)
        held = self._held(heldout)
        params = [*self.sas.parameters(), *self.sa.parameters()]
        opt = torch.optim.Adam(params, lr=lr, foreach=True)  # the loop's numbers, fewer ops
        best, since, kept = math.inf, 0, [p.detach().clone() for p in params]
        if held is not None:
            best = self._heldout_ce(held)[0]
        taken = 0
        for step in range(int(steps)):
            u = torch.rand(len(tasks), batch_size, generator=generator).to(self.device)
            x = torch.cat(
                [
                    d[(u[i] * d.shape[0]).long().clamp(max=d.shape[0] - 1)]
                    for i, d in enumerate(data)
                ]
            )
            if self.noise > 0:
                x = x + self.noise * torch.randn(x.shape, generator=generator).to(x)
            l_sas, l_sa = self._logits(x)
            loss = F.cross_entropy(l_sas, labels) + F.cross_entropy(l_sa, labels)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            taken = step + 1
            if held is not None and (taken % eval_every == 0 or taken == steps):
                ce = self._heldout_ce(held)[0]
                if ce < best:
                    best, since = ce, 0
                    kept = [p.detach().clone() for p in params]
                else:
                    since += 1
                    if patience > 0 and since >= patience:
                        break
        if held is None:
            return {"classifier_steps": float(taken), "classifier_heldout_ce": math.nan}
        with torch.no_grad():
            for p, k in zip(params, kept, strict=True):
                p.copy_(k)
        ce, acc = self._heldout_ce(held)
        return {
            "classifier_steps": float(taken),
            "classifier_heldout_ce": ce,
            "classifier_heldout_acc": acc,
        }

    def _held(
        self, heldout: tuple[Sequence[Any], Sequence[Any], Sequence[Any]] | None
    ) -> list[tuple[int, torch.Tensor]] | None:
        if heldout is None:
            return None
        out = []
        for k, (o, a, n) in enumerate(zip(*heldout, strict=True)):
            f = self._features(o, a, n)
            if f.shape[0] > 0:
                out.append((k, (f - self.mean) / self.std))
        return out or None

    @torch.no_grad()
    def _heldout_ce(self, held: list[tuple[int, torch.Tensor]]) -> tuple[float, float]:
        """Balanced held-out cross-entropy (mean over tasks, both classifiers averaged) and
        the (s, a, s') classifier's balanced accuracy."""
        ces, accs = [], []
        for k, x in held:
            l_sas, l_sa = self._logits(x)
            y = torch.full((x.shape[0],), k, dtype=torch.long, device=x.device)
            ces.append(0.5 * (F.cross_entropy(l_sas, y) + F.cross_entropy(l_sa, y)))
            accs.append((l_sas.argmax(-1) == y).float().mean())
        return float(torch.stack(ces).mean()), float(torch.stack(accs).mean())

    @torch.no_grad()
    def log_ratio(
        self, source_task: Any, target_task: Any, obs: Any, act: Any, next_obs: Any
    ) -> torch.Tensor:
        """log w_d `[M, ...]` of transitions `[M, ..., ·]` moved from `source_task[M]` to
        `target_task[M]`, clipped to [−max_log_w, max_log_w]."""
        x = self._features(obs, act, next_obs)
        lead = tuple(x.shape[:-1])
        flat = ((x - self.mean) / self.std).reshape(-1, x.shape[-1])
        src = torch.as_tensor(source_task).long().to(self.device)
        tgt = torch.as_tensor(target_task).long().to(self.device)
        shape = src.shape + (1,) * (len(lead) - src.dim())
        src_f = src.reshape(shape).expand(lead).reshape(-1)
        tgt_f = tgt.reshape(shape).expand(lead).reshape(-1)
        out = []
        chunk = 1 << 16
        for start in range(0, max(1, flat.shape[0]), chunk):
            sl = slice(start, start + chunk)
            l_sas, l_sa = self._logits(flat[sl])
            rows = torch.arange(l_sas.shape[0], device=self.device)
            j, i = tgt_f[sl], src_f[sl]
            lw = (l_sas[rows, j] - l_sas[rows, i]) - (l_sa[rows, j] - l_sa[rows, i])
            out.append(lw)
        log_w = torch.cat(out) if out else flat.new_zeros(0)
        bound = self.max_log_w
        return torch.nan_to_num(log_w, nan=-bound).clamp(-bound, bound).reshape(lead)
