"""`dr2` (ours, beyond the paper): doubly robust in the policy AND the dynamics.

Each step of the recursion carries a model-based control variate for the next state
(docs/design.md, "dr2"):

    y(t)       = r̂_j(t) + γ ( V̄(ŝ'_j) + w_d(t) (V_DR2(s_{t+1}) − V̄(s_{t+1})) )
    V_DR2(s_t) = V(s_t) + c_t (y(t) − Q(s_t, a_t)),

ŝ'_j = p_ψ^j's mean next state at (s_t, a_t), r̂_j(t) = task j's reward of (s_t, a_t, ŝ'_j)
(`TransferWindows.reward_model_next`), c_t = ρπ(t) (`trace: is`) or min(1, ρπ(t))
(`trace: retrace`), and y(t) the critic target of the transferred (s_t, a_t).

Why r̂_j and no reward term of the observed s'. For one step the estimator is the DR
estimate of Q_j(s, a) = E_{s'~P_j}[g(s')], g(s') = r_j(s, a, s') + γ V_DR2(s'), from a
sample s' ~ P_i, with the control variate h(s') = r_j(s, a, s') + γ V̄(s'):
E_{P_j}[h] + w_d (g(s') − h(s')). The reward terms of the observed s' cancel in
g − h = γ (V_DR2(s') − V̄(s')), and the model gives E_{P_j}[h] ≈ r̂_j + γ V̄(ŝ'_j). With an
exact critic (V = V_j^π, Q = Q_j^π, V̄ = V) and an exact model (ŝ'_j task j's next state, as
on deterministic dynamics), Q(s_t, a_t) = r̂_j(t) + γ V̄(ŝ'_j), so every bracket is
γ w_d (V_DR2(s_{t+1}) − V(s_{t+1})), which is 0 by induction from the bootstrap
V_DR2(s_{t+H}) = V̄(s_{t+H}): the estimate is V_j^π and the target Q_j^π for every w_d and
every c_t. A correction w_d (r_j(s, a, s') − r̂_j) would break this where the reward reads
the next state: the observed s' is task i's, and r_j of it is not part of Q_j
(tests/test_dr2.py checks both, against a hand recursion and a tabular MDP pair).

At w_d = 0 the target is the one-step model-based r̂_j + γ V̄(ŝ'_j); at w_d = 1 with
ŝ'_j = s' (and so r̂_j = r_j) it is `dr`'s r_j + γ V_DR(s_{t+1}) with the recursion of
Eq. 5. A terminal s' ends the window (V = 0 after it), and ŝ'_j counts as terminal with it
(the model predicts no termination; exact where the tasks share their terminations), so
the target there is r̂_j. Padding follows PreparedWindows. The weights are `drae`'s
(`kernel`, default between-task), ρ_l stays 0 by default (`rho_l: zero`: a floor under
w_d fights DR's shrinkage, which dr2 does not have: w_d → 0 gives the model-based target,
not a shrunk one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from drat_cli.api import TransferWindows, ValueTarget
from drat_cli.targets.drae import DRAEConfig, RecursiveTarget
from drat_cli.targets.estimators import PreparedWindows, dr2_values


@dataclass
class DR2Config(DRAEConfig):
    """Keys under `target:` for `dr2`: DRaE's keys (its kernels, ρ_max, weighting) and
    `trace`; the between-task kernel and ρ_l = 0 by default."""

    name: str = "dr2"
    kernel: str = "between-task"
    rho_l: str = "zero"
    trace: str = "is"  # is: c_t = ρπ(t) | retrace: c_t = min(1, ρπ(t))

    RANGES: ClassVar[dict[str, str]] = {"trace": "{is, retrace}"}


class PreparedModelWindows(PreparedWindows):
    """PreparedWindows plus r̂_j and V̄(ŝ'_j), neutralised on padding like the rest (r̂_j =
    the carried value, V̄(ŝ'_j) = 0 there, so the recursion gives the carry on padding)."""

    def __init__(self, windows: TransferWindows, max_log_rho_pi: float, name: str) -> None:
        super().__init__(windows, max_log_rho_pi)
        missing = [
            field
            for field in ("reward_model_next", "v_target_model_next")
            if getattr(windows, field) is None
        ]
        if missing:
            raise ValueError(
                f"target {name} needs the model's next state in its windows: "
                f"{' and '.join(missing)} (the transfer component fills them when "
                "`needs_model_next`)"
            )
        dt, dev = self.reward.dtype, self.reward.device
        carry = self.bootstrap[:, None].expand_as(self.reward)
        rm = torch.as_tensor(windows.reward_model_next).to(device=dev, dtype=dt)
        vm = torch.as_tensor(windows.v_target_model_next).to(device=dev, dtype=dt)
        self.reward_model = torch.where(self.valid, rm, carry)
        self.v_model = torch.where(self.valid, vm, torch.zeros_like(vm))
        self.y: torch.Tensor | None = None  # the critic targets, once estimated


class DR2Target(RecursiveTarget):
    """`dr2`: DR with a model-based control variate in every step (see the module)."""

    Config: ClassVar[type] = DR2Config
    name = "dr2"
    weight_kind = "drae"
    needs_model_next = True

    def __init__(self, cfg: Any = None) -> None:
        super().__init__(cfg)
        self.trace: str = str(getattr(self.cfg, "trace", "is"))

    def _prepare(self, windows: TransferWindows) -> PreparedWindows:
        return PreparedModelWindows(windows, float(self.cfg.max_log_rho_pi), self.name)

    def _estimate(self, p: PreparedWindows, gamma: float) -> torch.Tensor:
        assert isinstance(p, PreparedModelWindows)
        c = p.rho_pi if self.trace == "is" else p.rho_pi.clamp(max=1.0)
        est, p.y = dr2_values(
            p.reward_model,
            p.v,
            p.q,
            c,
            p.w_d,
            p.v_target_next,
            p.v_model,
            p.bootstrap,
            gamma,
            p.done,
            clip=float(self.cfg.max_abs_value),
        )
        return est

    def _critic_targets(
        self, p: PreparedWindows, nxt: torch.Tensor, windows: TransferWindows, gamma: float
    ) -> torch.Tensor:
        """The recursion's own y(t) (computed with V_DR2(s_{t+1}) = `nxt`)."""
        del nxt, windows, gamma
        assert isinstance(p, PreparedModelWindows) and p.y is not None
        return p.y


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[ValueTarget] = DR2Target
