"""MAML's baselines as the transfer component sees them (api.WindowCritic).

The "latent" of a task under MAML is its fitted linear baseline: z_j = the coefficients of
task j's baseline (`[B, F]`, one row per window), so V̂_j(s_t) = features(s_t, t) · z_j and
V̄ = V̂ (there is no target network). Q̂ has two forms (`base.q_hat`):
- `td` (default; docs/design.md, "The MAML base"): Q̂_j(s_t, a_t) = r_j(t) + γ (1 − d_t)
  V̂_j(s_{t+1}). With ρπ = 1 and w_d = 1 the DR recursion then returns V̂_j itself, and a
  transferred step's advantage y − V̂_j(s_t) is its one-step TD residual under task j's
  baseline.
- `value`: Q̂_j(s_t, a_t) = V̂_j(s_t), an action-free control variate. With ρπ = 1 and
  w_d = 1 DR is then the discounted return of the window (bootstrapped with V̂_j where it
  is cut), so over whole trajectories a transferred copy of a task's own episode gets
  exactly its GAE(λ = 1) advantage, G_t − V̂_j(s_t).
Every transferred action was drawn from the pre-update policy π_θ, the very policy the
inner step differentiates, so `behaviour_is_policy` is True: log π is the stored log μ and
ρπ = 1 exactly. Relabelers that need a Q critic (HFR's utilities) are refused by the base.
The coefficients live on the base's device (`run.device`); window values are computed on
the device of their windows, start values come back to the host as numpy.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from drat_cli.api import WindowValues
from drat_cli.bases.maml.baseline import features

Q_HATS = ("td", "value")


class MamlCritic:
    behaviour_is_policy = True
    reward_scale = 1.0
    reward_field = "reward"

    def __init__(
        self,
        n_tasks: int,
        n_feat: int,
        horizon: int,
        discount: float,
        q_hat: str,
        device: torch.device | str = "cpu",
    ) -> None:
        if q_hat not in Q_HATS:
            raise ValueError(
                f"base.q_hat={q_hat!r} is not valid; valid values: {', '.join(Q_HATS)}."
            )
        # every task's baseline
        self.coef = torch.zeros(n_tasks, n_feat, dtype=torch.float64, device=device)
        self.horizon = int(horizon)
        self.discount = float(discount)
        self.q_hat = q_hat

    def _rows(self, task_ids: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(task_ids, dtype=np.int64)).to(self.coef.device)

    def set_baselines(self, task_ids: np.ndarray, coef: np.ndarray | torch.Tensor) -> None:
        self.coef[self._rows(task_ids)] = torch.as_tensor(coef, dtype=torch.float64).to(
            self.coef.device
        )

    def _value(self, obs: torch.Tensor, step: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        f = features(obs.double(), step.to(obs.device), self.horizon)  # [B, H, F]
        return (f * z.to(obs.device).double()[:, None, :]).sum(-1).float()

    @torch.no_grad()
    def window_values(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        pre_tanh_action: torch.Tensor,
        next_obs: torch.Tensor,
        z: torch.Tensor,
        needs_critic: bool,
        window: Mapping[str, torch.Tensor] | None = None,
    ) -> WindowValues:
        """V̂_j, Q̂_j, V̂_j(s') (also as V̄) under the baselines `z[B]`; log π = log μ."""
        if window is None or "step" not in window:
            raise ValueError("MAML's baseline needs each window step's index (window['step'])")
        step = window["step"]
        v = self._value(obs, step, z)
        v_next = self._value(next_obs, step + 1, z)
        if self.q_hat == "td":
            not_done = (~window["terminal"].bool()).float()
            q = window[self.reward_field].float() + self.discount * not_done * v_next
        else:
            q = v
        log_pi = window.get("behaviour_logp", torch.zeros_like(v))
        return WindowValues(v=v, q=q, v_next=v_next, v_target_next=v_next, log_pi=log_pi)

    def infer_z(self, task_ids: np.ndarray) -> torch.Tensor:
        """[K, F] the tasks' baseline coefficients (their "latent" here)."""
        return self.coef[self._rows(task_ids)].float()

    # -- api.CriticView, for relabelers ---------------------------------------------------
    @torch.no_grad()
    def start_values(
        self, task_ids: np.ndarray, start_obs: np.ndarray, kind: str = "q"
    ) -> np.ndarray:
        """[K, N]: V̂_k(s0_n) at t = 0 (AIR's advantage tie-break); the linear baseline is
        this base's only value, so it stands for both `kind`s (it has no Q critic)."""
        del kind
        dev = self.coef.device
        s0 = torch.as_tensor(np.asarray(start_obs), dtype=torch.float64).to(dev)
        step = torch.zeros(s0.shape[0], dtype=torch.long, device=dev)
        f = features(s0, step, self.horizon)  # [N, F]
        coef = self.coef[self._rows(task_ids)]  # [K, F]
        return (coef @ f.T).cpu().numpy()

    def utility(self, *args: np.ndarray) -> np.ndarray:
        raise ValueError("the maml base has no Q critic: relabelers that need one (hfr) cannot run")

    def start_obs(self, task_ids: np.ndarray, n: int) -> np.ndarray:
        raise ValueError("the maml base has no Q critic: relabelers that need one (hfr) cannot run")

    def own_context(self, task_ids: np.ndarray, n: int) -> dict[str, np.ndarray]:
        raise ValueError("the maml base has no context encoder (hfr cannot run on it)")
