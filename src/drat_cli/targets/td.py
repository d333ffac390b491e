"""`td`: the plain relabelled TD target `r_j + γ (1 − d) V̄(s')` (what HTR, HFR and AIR use).

No importance weights and no dynamics model: transferred transitions are treated as if
they had been collected in the target task.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from drat_cli.api import DynamicsModel, TargetOutput, TransferWindows, ValueTarget
from drat_cli.targets.estimators import PreparedWindows


@dataclass
class TDConfig:
    """Keys under `target:` for `td`."""

    name: str = "td"
    # no `horizon`: td reads each transferred step on its own (windows of one step), so a
    # window length would be a key that changes nothing


class UnweightedTarget:
    """The members of a stateless value target without dynamics weights (w_d ≡ 1), no V
    estimator of its own and nothing to checkpoint: `td`'s, and a plugin's to inherit."""

    def dynamics_weights(
        self,
        source_task: torch.Tensor,
        target_task: torch.Tensor,
        obs: torch.Tensor,
        act: torch.Tensor,
        next_obs: torch.Tensor,
        dynamics: DynamicsModel | None = None,
        rho_l: float = 0.0,
        valid: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """All ones `[M, T]` where `obs` lives: no dynamics weight."""
        obs = torch.as_tensor(obs)
        return torch.ones(tuple(obs.shape[:2]), dtype=torch.float32, device=obs.device), {}

    def values(self, windows: TransferWindows, gamma: float) -> None:
        """No estimator of V of its own."""
        return None

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state


class TDTarget(UnweightedTarget):
    """One-step relabelled TD target; stateless."""

    Config: ClassVar[type] = TDConfig
    name = "td"
    horizon = 1  # single steps: the transfer budget is `transfer.batch_size` transitions
    needs_dynamics: bool = False
    needs_critic: bool = False  # the base need not evaluate V, Q or π on transferred windows
    updates_rho_l: bool = False
    rho_l_mode: str = "clipped_mean"  # never read: ρ_l does not follow this target
    needs_classifier: bool = False
    needs_heldout_rmse: bool = False
    needs_model_next: bool = False
    metrics: tuple[str, ...] = ("target_mean", "target_std")
    plots: ClassVar[dict[str, str]] = {}

    def __init__(self, cfg: Any = None) -> None:
        self.cfg = cfg if cfg is not None else self.Config()
        self.name = str(self.cfg.name)

    @torch.no_grad()
    def targets(self, windows: TransferWindows, gamma: float, rho_l: float = 0.0) -> TargetOutput:
        """`r + γ (1 − done) V̄(s_{t+1})` per step `[B, H]`; padded steps get 0."""
        p = PreparedWindows(windows, max_log_rho_pi=0.0)
        not_done = (~p.done).to(p.reward.dtype)
        y = torch.where(p.valid, p.reward + gamma * not_done * p.v_target_next, 0.0)
        mean, std = p.masked_stats(y)
        return TargetOutput(y, {"target_mean": mean, "target_std": std}, None, None)


# mypy checks this built-in against the protocol in drat_cli.api (`make lint` fails on a drift)
_: type[ValueTarget] = TDTarget
