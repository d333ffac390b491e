"""`td-lambda`: the λ-return over transferred windows, a value target written as a plugin.

    G_t = r_t + γ (1 − d_t) [(1 − λ) V̄(s_{t+1}) + λ G_{t+1}],

with G at the step after a window's last valid step taken as V̄ there. λ = 0 over
single steps (`target.horizon=1`) is the built-in `td` target exactly (`r + γ (1 − d)
V̄(s')` on the same rows; a longer window gives the same one-step targets on other rows,
since windows are drawn differently); λ = 1 the window's discounted return bootstrapped
at its end. No importance weights: like `td`, it treats transferred
steps as if they had been collected in the target task.

A value target's `horizon` is the window length the transfer component samples; it is
read whatever `needs_critic` says, so a multi-step target that needs only V̄
(`needs_critic = False`, no V, Q or π evaluated) still gets windows of `horizon` steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from drat_cli.plugin import (
    PreparedWindows,
    TargetOutput,
    TransferWindows,
    UnweightedTarget,
    check_config,
)


@dataclass
class TDLambdaConfig:
    """Keys under `target:` for `td-lambda`."""

    name: str = "td-lambda"
    horizon: int = 10  # window length H (the λ-return looks at most H − 1 steps ahead)
    lam: float = 0.9  # λ: 0 is one-step TD, 1 the window's return

    RANGES: ClassVar[dict[str, str]] = {"horizon": ">= 1", "lam": "[0, 1]"}


class TDLambda(UnweightedTarget):
    """λ-returns of transferred windows; stateless, with no dynamics weight
    (`UnweightedTarget` gives those members)."""

    Config: ClassVar[type] = TDLambdaConfig
    name = "td-lambda"
    needs_critic: bool = False  # only V̄(s_{t+1}) is read, never V, Q or log π
    needs_dynamics: bool = False
    updates_rho_l: bool = False
    needs_model_next: bool = False
    metrics: tuple[str, ...] = ("target_mean", "target_std")
    plots: ClassVar[dict[str, str]] = {}

    def __init__(self, cfg: Any = None) -> None:
        self.cfg = cfg if cfg is not None else TDLambdaConfig()
        # a composed config is checked against RANGES already; this is for TDLambda(cfg)
        check_config(self.cfg, TDLambdaConfig, "target")
        self.name = str(self.cfg.name)
        self.horizon = int(self.cfg.horizon)
        self.lam = float(self.cfg.lam)

    @torch.no_grad()
    def targets(self, windows: TransferWindows, gamma: float, rho_l: float = 0.0) -> TargetOutput:
        """The λ-return of every step `[B, H]`, backwards over each window; padded steps 0."""
        p = PreparedWindows(windows, max_log_rho_pi=0.0)
        not_done = (~p.done).to(p.reward.dtype)
        H = p.reward.shape[1]
        y = torch.zeros_like(p.reward)
        after = p.v_target_next[:, H - 1]  # G after the window: V̄ at its end
        for t in range(H - 1, -1, -1):
            has_next = p.valid[:, t + 1] if t + 1 < H else torch.zeros_like(p.valid[:, t])
            g_next = torch.where(has_next, after, p.v_target_next[:, t])
            mix = (1.0 - self.lam) * p.v_target_next[:, t] + self.lam * g_next
            y[:, t] = p.reward[:, t] + gamma * not_done[:, t] * mix
            after = y[:, t]
        y = torch.where(p.valid, y, 0.0)
        mean, std = p.masked_stats(y)
        return TargetOutput(y, {"target_mean": mean, "target_std": std}, None, None)
