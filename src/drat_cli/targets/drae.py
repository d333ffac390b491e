"""`dr` (direct DR, paper Sec. 3.2) and `drae` (DRaT's DRaE, Alg. 1) value targets.

Both run the per-decision DR recursion (paper Eq. 5, docs/design.md) over `[B, H]` windows,

    V_DR(s_t) = V(s_t) + ρπ(t) [r_j(t) + γ w_d(t) V_DR(s_{t+1}) − Q(s_t, a_t)],

and give the critic target `r_j(t) + γ w_d(t) V_DR(s_{t+1})` for every step. They differ
in the dynamics weight w_d computed once per transfer set by `dynamics_weights`:

- `dr`:   w_d = p_ψ^j(s'|s,a) / p_ψ^i(s'|s,a), unclipped (a finite guard `max_log_w_d` only).
- `drae`: w_d = clip(p_ψ^j(s'|s,a) / N(s'; s', σ), ρ_l, ρ_max), ρ_l from Eq. 10 (below),
  by default (`kernel: paper`); `kernel` picks another log-ratio from targets/kernels.py
  (`between-task`, with `bandwidth: spread | model_rmse`, `smoothed-ratio`, `classifier`:
  the DARC-style ratio of targets/classifier.py, or `one`: w_d ≡ 1), clipped the same way;
  `rho_max: null` leaves it unclipped above (Algorithm 1).

`weighting: loss` (the self-normalised weighted DR) runs the recursion with w_d = 1 and
returns w_d as per-row loss weights (`TargetOutput.row_weights`), which the transfer
component turns into w_d / mean_slot(w_d), clipped to [0, 5]; `weighting: target` (the
default) keeps w_d inside the recursion.

Targets hold no state: ρ_l is the transfer component's (transfer/component.py). Each
`targets` call returns ρ_var (Eq. 10 with the critic standing in for V_j, and the window's
own V_DR(s_{t+1})) on its valid transitions; at the end of an iteration the transfer
component sets ρ_l to the mean of clip(ρ_var, 0, 1) over them (`rho_l_update`;
denominators below 1e-8 in magnitude left out; ρ_l unchanged when no transition was kept)
when `updates_rho_l` (`drae`'s `rho_l: mean` takes the unclipped mean instead, clamped
to [0, 1] only where it is the lower clip; `rho_l: zero` keeps ρ_l at 0). Weights of a
transfer set built after that use the new ρ_l, as in Alg. 1 (line 10 uses the ρ_l that
line 13 set in the previous iteration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from drat_cli.api import DynamicsModel, TargetOutput, TransferWindows, ValueTarget, optional_member
from drat_cli.ranges import check_config
from drat_cli.targets.estimators import (
    RHO_VAR_EPS,
    PreparedWindows,
    dr_values,
    drae_log_ratio,
    drae_weights,
    log_ratio_to_weight,
    next_values,
    rho_l_update,
    rho_var,
)
from drat_cli.targets.kernels import (
    between_task_log_weight,
    between_task_spread,
    masked_quantiles,
    model_based_targets,
    model_rmse_log_weight,
    smoothed_ratio_log_weight,
)

WEIGHT_KINDS = ("drae", "direct", "none")
# w_d quantiles over the valid transferred steps, logged as target/w_d_q05 … target/w_d_q95
W_D_QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
# transitions per batched all-tasks prediction: K × this × d floats held at once at most
KERNEL_CHUNK_ELEMENTS = 1 << 22

# what `targets` reports for every batch of windows (the transfer component averages them
# over an iteration and adds the weights' diagnostics; logged under `target/`)
TARGET_DIAGNOSTICS = (
    "rho_pi_mean",
    "rho_pi_std",
    "rho_pi_frac_clipped",
    "w_d_mean",
    "w_d_std",
    "w_d_frac_at_rho_l",
    "rho_l",
    "rho_var_mean",
    "rho_var_frac_kept",
    "v_est_mean",
    "v_est_std",
    "v_mean",
    "target_mean",
    "target_std",
    "target_frac_at_bound",
    "rho_var_count",
)
# what `dynamics_weights` may report once per transfer set, by weight kind and kernel: σ
# (paper), τ (between-task, smoothed-ratio), the clip fractions and mean log ratio
# (`_clip_diag`), the guard's fraction (direct) and w_d's quantiles (`_quantile_diag`)
WEIGHT_DIAGNOSTICS = (
    "sigma",
    "tau_mean",
    "log_ratio_mean",
    "w_d_frac_clipped_low",
    "w_d_frac_clipped_high",
    "w_d_frac_guarded",
    *(f"w_d_q{round(q * 100):02d}" for q in W_D_QUANTILES),
)
# every diagnostic a recursive target reports: its `metrics`
DIAGNOSTICS = TARGET_DIAGNOSTICS + WEIGHT_DIAGNOSTICS


@dataclass
class DRConfig:
    """Keys under `target:` for `dr`."""

    name: str = "dr"
    horizon: int = 20  # window length H of the recursion (full trajectories when H >= T)
    log_ratio: str = "joint"  # joint | per_dim (log ratio divided by the state dim)
    max_log_rho_pi: float = 3.0  # ρπ = exp(min(log π − log μ, this)) keeps ρπ ≤ e^3 ≈ 20
    max_log_w_d: float = 10.0  # numerical guard only: |log w_d| ≤ this (w_d ≤ 2.2e4)
    max_abs_value: float = 1e6  # numerical guard: estimates and targets clamped to ±this
    # target: w_d inside the recursion (Eq. 5) | loss: the self-normalised weighted DR, the
    # recursion with w_d = 1 and each transferred row's loss weighted by w_d / mean_slot(w_d),
    # clipped to [0, 5] (docs/design.md, "weighting")
    weighting: str = "target"

    RANGES: ClassVar[dict[str, str]] = {
        "horizon": ">= 1",
        "log_ratio": "{joint, per_dim}",
        "max_log_rho_pi": ">= 0",
        "max_log_w_d": ">= 0",
        "max_abs_value": "> 0",
        "weighting": "{target, loss}",
    }


@dataclass
class DRAEConfig:
    """Keys under `target:` for `drae`."""

    name: str = "drae"
    horizon: int = 20  # window length H of the recursion (full trajectories when H >= T)
    sigma: float | None = None  # reference std σ; None = the smallest std p_ψ^j predicts
    rho_max: float | None = 1.0  # upper clip of w_d; None (null): none, as in Algorithm 1
    log_ratio: str = "joint"  # joint | per_dim (geometric mean over state dims); every kernel
    max_log_rho_pi: float = 3.0  # ρπ = exp(min(log π − log μ, this)) keeps ρπ ≤ e^3 ≈ 20
    max_abs_value: float = 1e6  # numerical guard: estimates and targets clamped to ±this
    # the log-ratio behind w_d (docs/design.md, "Dynamics weights"; targets/kernels.py):
    # paper (Alg. 1 line 10 with σ) | between-task (reference std widened by the tasks'
    # spread τ) | smoothed-ratio (p_j / p_i, both smoothed by τ; ours) | one (w_d ≡ 1)
    # | classifier (DARC-style density ratio of two task classifiers, mean one)
    kernel: str = "paper"
    # between-task's width per dimension: spread (s² = σ_j² + τ², the default) | model_rmse
    # (s = p_ψ^j's held-out RMSE of its predicted mean, per dimension)
    bandwidth: str = "spread"
    # ρ_l (Eq. 10): clipped_mean (mean of clip(ρ_var, 0, 1)) | mean (the paper's plain mean,
    # clamped to [0, 1] only where it is w_d's lower clip) | zero (ρ_l stays 0)
    rho_l: str = "clipped_mean"
    # target: w_d inside the recursion | loss: the recursion with w_d = 1 and each transferred
    # row's loss weighted by w_d / mean_slot(w_d), clipped to [0, 5] (self-normalised)
    weighting: str = "target"
    # kernel: classifier. Two MLPs over the train-task ids, on (s, a, s') and on (s, a),
    # refitted every iteration on the stores (newest 10 % held out for early stopping)
    classifier_hidden: list[int] = field(default_factory=lambda: [64, 64])
    classifier_noise: float = 0.1  # std of the N(0, noise²) added to normalised inputs
    classifier_steps: int = 1000  # Adam steps at most
    classifier_batch_size: int = 128  # transitions per task per step
    classifier_lr: float = 1e-3
    classifier_eval_every: int = 25  # held-out cross-entropy measured every this many steps
    classifier_patience: int = 4  # evaluations without improvement before stopping
    classifier_max_log_w: float = 3.0  # log w_d clipped to [−this, this]

    RANGES: ClassVar[dict[str, str]] = {
        "horizon": ">= 1",
        "sigma": "> 0",
        "rho_max": "> 0",
        "log_ratio": "{joint, per_dim}",
        "max_log_rho_pi": ">= 0",
        "max_abs_value": "> 0",
        "kernel": "{paper, between-task, smoothed-ratio, one, classifier}",
        "bandwidth": "{spread, model_rmse}",
        "rho_l": "{mean, clipped_mean, zero}",
        "weighting": "{target, loss}",
        "classifier_hidden": ">= 1",
        "classifier_noise": ">= 0",
        "classifier_steps": ">= 1",
        "classifier_batch_size": ">= 1",
        "classifier_lr": "> 0",
        "classifier_eval_every": ">= 1",
        "classifier_patience": ">= 0",
        "classifier_max_log_w": "> 0",
    }


class RecursiveTarget:
    """Shared machinery of `is`, `dr` and `drae`: weights and the recursion's targets.

    Subclasses set `Config`, `weight_kind` (drae | direct | none) and `_estimate`.
    """

    Config: ClassVar[type]
    weight_kind: str = "drae"
    needs_critic: bool = True
    needs_model_next: bool = False
    metrics: tuple[str, ...] = DIAGNOSTICS  # those of `targets` and of `dynamics_weights`
    plots: ClassVar[dict[str, str]] = {
        "rho_pi_mean": "mean ρπ of transferred transitions",
        "w_d_mean": "mean dynamics weight w_d",
        "rho_l": "ρ_l (DRaE's lower clip)",
        "v_est_std": "std of the estimates V̂ (Fig. 1)",
    }

    def __init__(self, cfg: Any = None) -> None:
        self.cfg = cfg if cfg is not None else self.Config()
        check_config(self.cfg, self.Config, "target")  # its RANGES, as a composed config's
        self.name: str = str(self.cfg.name)
        if self.weight_kind not in WEIGHT_KINDS:  # a subclass's, not a config key
            raise ValueError(f"target {self.name}: dynamics weight must be one of {WEIGHT_KINDS}")
        self.horizon: int = int(self.cfg.horizon)
        # keys a subclass's Config may lack (dr has no kernel): these defaults stand in
        self.kernel: str = str(getattr(self.cfg, "kernel", "paper"))
        self.rho_l_mode: str = str(getattr(self.cfg, "rho_l", "clipped_mean"))
        self.weighting: str = str(getattr(self.cfg, "weighting", "target"))
        self.bandwidth: str = str(getattr(self.cfg, "bandwidth", "spread"))
        if self.bandwidth == "model_rmse" and self.kernel != "between-task":
            raise ValueError(
                f"target {self.name}: bandwidth=model_rmse is the between-task kernel's width; "
                f"kernel={self.kernel!r} has none (valid with it: bandwidth=spread)"
            )
        drae = self.weight_kind == "drae"
        self.needs_dynamics: bool = self.needs_model_next or (
            self.weight_kind != "none" and not (drae and self.kernel == "one")
        )
        self.needs_classifier: bool = drae and self.kernel == "classifier"
        self.needs_heldout_rmse: bool = self.bandwidth == "model_rmse"
        self.updates_rho_l: bool = drae and self.rho_l_mode != "zero"

    # ------------------------------------------------------------ weights
    @torch.no_grad()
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
        """w_d `[M, T]` of transitions `obs/act/next_obs[M, T, ·]` moved from source to target,
        and diagnostics of the weights.

        Called once per iteration when the transfer set is built; the transfer component
        stores the result in `TransferWindows.w_d`. Padded steps (`valid` False; None: every
        step exists) get finite (ignored) weights. `rho_l` is DRaE's lower clip (Alg. 1
        line 10), clamped to [0, 1] here. The weights are computed and returned where
        `obs` lives (the dynamics model is expected there too).
        """
        obs = torch.as_tensor(obs)
        shape, dev = tuple(obs.shape[:2]), obs.device
        if self.weight_kind == "none":
            return torch.ones(shape, dtype=torch.float32, device=dev), {}
        mask = (
            torch.ones(shape, dtype=torch.bool, device=dev)
            if valid is None
            else torch.as_tensor(valid, dtype=torch.bool).to(dev).reshape(shape)
        )
        if self.weight_kind == "drae" and self.kernel == "one":
            w = torch.ones(shape, dtype=torch.float32, device=dev)
            return w, _quantile_diag(w, mask)
        if dynamics is None:
            raise ValueError(f"target {self.name} needs a dynamics model for its weights")
        # padded steps are zeroed before any prediction and left out of σ and every
        # diagnostic (their weights stay finite and are ignored by the recursions)
        m3 = mask[..., None]
        obs = torch.where(m3, obs, 0.0)
        act = torch.where(m3, torch.as_tensor(act).to(dev), 0.0)
        next_obs = torch.where(m3, torch.as_tensor(next_obs).to(dev), 0.0)
        source_task = torch.as_tensor(source_task).to(dev)
        target_task = torch.as_tensor(target_task).to(dev)
        if self.weight_kind == "drae" and self.kernel == "classifier":
            return self._classifier_weights(
                source_task, target_task, obs, act, next_obs, dynamics, rho_l, mask
            )
        if self.weight_kind == "drae" and self.kernel != "paper":
            return self._kernel_weights(
                source_task, target_task, obs, act, next_obs, dynamics, rho_l, mask
            )
        mode = str(self.cfg.log_ratio)
        lp_j = dynamics.log_prob(target_task, obs, act, next_obs)
        d = int(dynamics.obs_dim)
        if self.weight_kind == "direct":
            lp_i = dynamics.log_prob(source_task, obs, act, next_obs)
            log_w = lp_j - lp_i
            log_w = log_w / d if mode == "per_dim" else log_w
            bound = float(self.cfg.max_log_w_d)
            w = torch.exp(torch.nan_to_num(log_w, nan=-math.inf).clamp(-bound, bound))
            return w, {"w_d_frac_guarded": float((log_w.abs() > bound).float().mean())}
        sigma = self.cfg.sigma
        if sigma is None:
            # the smallest std p_ψ^j predicts on the valid transferred steps only
            tgt = torch.as_tensor(target_task).long().reshape(-1, 1).expand(shape)
            sigma = (
                dynamics.min_std(tgt[mask], obs[mask], act[mask])
                if bool(mask.any())
                else dynamics.min_std()
            )
        rho_max = _rho_max(self.cfg)
        rho_l = _clip_bound(rho_l)
        w = drae_weights(lp_j, float(sigma), d, rho_l, rho_max, mode)
        log_w = drae_log_ratio(lp_j, float(sigma), d, mode)
        return w, {
            "sigma": float(sigma),
            **_clip_diag(log_w, mask, rho_l, rho_max),
            **_quantile_diag(w, mask),
        }

    def _kernel_weights(
        self,
        source_task: torch.Tensor,
        target_task: torch.Tensor,
        obs: torch.Tensor,
        act: torch.Tensor,
        next_obs: torch.Tensor,
        dynamics: DynamicsModel,
        rho_l: float,
        mask: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """`drae`'s w_d under `kernel: between-task | smoothed-ratio` (targets/kernels.py).

        All quantities live in the ensemble's normalised state-change space; the predicted
        means of all K train tasks come from one batched call per chunk of trajectories.
        The caller has zeroed padded steps; they are left out of every diagnostic.
        """
        shape = tuple(mask.shape)
        mode = str(self.cfg.log_ratio)
        o, a, n = obs, act, next_obs
        tgt = torch.as_tensor(target_task).long().reshape(-1)
        src = torch.as_tensor(source_task).long().reshape(-1)
        k, d = int(dynamics.n_tasks), int(dynamics.obs_dim)
        per = max(1, KERNEL_CHUNK_ELEMENTS // max(1, k * max(1, shape[1]) * d))
        logs, taus = [], []
        for start in range(0, shape[0], per):
            sl = slice(start, start + per)
            rows = torch.arange(o[sl].shape[0], device=o.device)
            means, stds = dynamics.predict_all_tasks(o[sl], a[sl])  # [K, m, T, d]
            y = dynamics.normalised_delta(o[sl], n[sl]).to(means)
            tau = between_task_spread(means)
            mean_j, std_j = means[tgt[sl], rows], stds[tgt[sl], rows]
            if self.kernel == "between-task" and self.bandwidth == "model_rmse":
                rmse = _heldout_rmse(dynamics).to(means)[tgt[sl]][:, None, :]  # [m, 1, d]
                lw = model_rmse_log_weight(y, mean_j, rmse, mode)
            elif self.kernel == "between-task":
                lw = between_task_log_weight(y, mean_j, std_j, tau, mode)
            else:
                mean_i, std_i = means[src[sl], rows], stds[src[sl], rows]
                lw = smoothed_ratio_log_weight(y, mean_j, std_j, mean_i, std_i, tau, mode)
            logs.append(lw)
            taus.append(tau)
        log_w = torch.cat(logs).to(torch.float32).reshape(shape)
        tau_all = torch.cat(taus).reshape(*shape, d)
        rho_max = _rho_max(self.cfg)
        lo = _clip_bound(rho_l)
        w = log_ratio_to_weight(log_w, lo, rho_max)
        tau_mean = float(tau_all[mask].mean()) if bool(mask.any()) else math.nan
        return w, {
            **_clip_diag(log_w, mask, lo, rho_max),
            "tau_mean": tau_mean,
            **_quantile_diag(w, mask),
        }

    def _classifier_weights(
        self,
        source_task: torch.Tensor,
        target_task: torch.Tensor,
        obs: torch.Tensor,
        act: torch.Tensor,
        next_obs: torch.Tensor,
        dynamics: DynamicsModel,
        rho_l: float,
        mask: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """`kernel: classifier`: log w_d from the task classifiers the transfer component
        fitted this iteration (targets/classifier.py), clipped like every kernel's."""
        clf = optional_member(dynamics, DynamicsModel, "classifier")
        if clf is None:
            raise ValueError(
                f"target {self.name}: kernel=classifier needs the task classifier the transfer "
                "component fits each iteration (dynamics.classifier is not set)"
            )
        log_w = clf.log_ratio(source_task, target_task, obs, act, next_obs).to(torch.float32)
        log_w = log_w.to(obs.device).reshape(tuple(mask.shape))
        rho_max = _rho_max(self.cfg)
        lo = _clip_bound(rho_l)
        w = log_ratio_to_weight(log_w, lo, rho_max)
        return w, {**_clip_diag(log_w, mask, lo, rho_max), **_quantile_diag(w, mask)}

    # ------------------------------------------------------------ targets
    def _prepare(self, windows: TransferWindows) -> PreparedWindows:
        return PreparedWindows(windows, float(self.cfg.max_log_rho_pi))

    def _estimate(self, p: PreparedWindows, gamma: float) -> torch.Tensor:
        clip = float(self.cfg.max_abs_value)
        return dr_values(p.reward, p.v, p.q, p.rho_pi, p.w_d, p.bootstrap, gamma, p.done, clip=clip)

    @torch.no_grad()
    def values(self, windows: TransferWindows, gamma: float) -> torch.Tensor:
        """The estimates V̂(s_t) themselves (V_DR, or V_IS for `is`) `[B, H]`, 0 where padded.

        For diagnostics such as the value error against Monte-Carlo returns.
        """
        p = self._prepare(windows)
        if self.weighting == "loss":
            p.w_d = p.valid.to(p.w_d.dtype)  # the bootstrap keeps w_d = 1
        return torch.where(p.valid, self._estimate(p, gamma), 0.0)

    @torch.no_grad()
    def targets(self, windows: TransferWindows, gamma: float, rho_l: float = 0.0) -> TargetOutput:
        """Critic targets `r(t) + γ w_d(t) V̂(s_{t+1})` `[B, H]` (0 where padded), diagnostics,
        and ρ_var with the mask of the transitions that count towards ρ_l."""
        p = self._prepare(windows)
        w_d = p.w_d  # the weights as computed (diagnostics, and `weighting: loss`'s rows)
        if self.weighting == "loss":
            p.w_d = p.valid.to(w_d.dtype)  # the bootstrap keeps w_d = 1
        est = self._estimate(p, gamma)
        nxt = next_values(est, p.bootstrap, p.done)
        bound = float(self.cfg.max_abs_value)
        y = torch.where(
            p.valid, self._critic_targets(p, nxt, windows, gamma).clamp(-bound, bound), 0.0
        )
        rv, keep = rho_var(p.rho_pi, p.v, p.v_next, nxt, gamma, RHO_VAR_EPS)
        keep = keep & p.valid
        rv_mean = rho_l_update([rv], [keep])
        rho_mean, rho_std = p.masked_stats(p.rho_pi)
        w_mean, w_std = p.masked_stats(w_d)
        est_mean, est_std = p.masked_stats(est)
        y_mean, y_std = p.masked_stats(y)
        if self.weight_kind == "drae":
            at_low = w_d <= _clip_bound(rho_l) * (1.0 + 1e-6)
        else:
            at_low = torch.zeros_like(p.valid)
        diag = {
            "rho_pi_mean": rho_mean,
            "rho_pi_std": rho_std,
            "rho_pi_frac_clipped": p.frac(p.rho_pi_clipped),
            "w_d_mean": w_mean,
            "w_d_std": w_std,
            "w_d_frac_at_rho_l": p.frac(at_low),
            "rho_l": rho_l,
            "rho_var_mean": rv_mean if rv_mean is not None else 0.0,
            "rho_var_frac_kept": p.frac(keep),
            "v_est_mean": est_mean,
            "v_est_std": est_std,
            "v_mean": p.masked_stats(p.v)[0],
            "target_mean": y_mean,
            "target_std": y_std,
            "target_frac_at_bound": p.frac((y.abs() >= bound) | (est.abs() >= bound)),
        }
        rows = torch.where(p.valid, w_d, 0.0) if self.weighting == "loss" else None
        return TargetOutput(y, diag, rv, keep, rows)

    def _critic_targets(
        self, p: PreparedWindows, nxt: torch.Tensor, windows: TransferWindows, gamma: float
    ) -> torch.Tensor:
        """`r(t) + γ w_d(t) V̂(s_{t+1})` (Eq. 5's one-step target with the window's estimate)."""
        del windows
        return p.reward + gamma * p.w_d * nxt

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state


class DRTarget(RecursiveTarget):
    """Direct DR (Sec. 3.2): unbiased with the true ratios, high variance with large ones."""

    Config: ClassVar[type] = DRConfig
    name = "dr"
    weight_kind = "direct"


class DRAETarget(RecursiveTarget):
    """DRaE (Alg. 1): DR with w_d = clip(p^j / N(σ), ρ_l, ρ_max) and ρ_l from Eq. 10."""

    Config: ClassVar[type] = DRAEConfig
    name = "drae"
    weight_kind = "drae"


def _rho_max(cfg: Any) -> float | None:
    """`target.rho_max`: the upper clip of w_d, None (null) for none (Algorithm 1)."""
    value = getattr(cfg, "rho_max", 1.0)
    return None if value is None else float(value)


def _heldout_rmse(dynamics: DynamicsModel) -> torch.Tensor:
    """p_ψ's held-out RMSE of the predicted mean per task and dimension `[K, d]`
    (`bandwidth: model_rmse`; the transfer component measures it after every fit)."""
    rmse = optional_member(dynamics, DynamicsModel, "heldout_rmse")
    if rmse is None:
        raise ValueError(
            "bandwidth=model_rmse needs p_ψ's held-out RMSE (dynamics.heldout_rmse), which "
            "the transfer component measures after each fit"
        )
    return torch.as_tensor(rmse)


def _clip_bound(rho_l: float) -> float:
    """ρ_l as w_d's lower clip: clamped to [0, 1] (`rho_l: mean` may leave that range)."""
    return min(max(float(rho_l), 0.0), 1.0)


def _clip_diag(
    log_w: torch.Tensor, valid: torch.Tensor, lo: float, hi: float | None
) -> dict[str, float]:
    """How often the log-weights of the valid steps hit w_d's clips [lo, hi], and their mean
    (`hi` None: no upper clip, so none hits it)."""
    lv = log_w[valid]
    n_valid = max(1, int(valid.sum()))
    log_lo = math.log(lo) if lo > 0 else -math.inf
    hi = math.inf if hi is None else hi
    return {
        "w_d_frac_clipped_low": float((~(lv > log_lo)).sum()) / n_valid,
        "w_d_frac_clipped_high": float((lv > math.log(hi)).sum()) / n_valid,
        "log_ratio_mean": float(torch.nan_to_num(lv).clamp(-1e6, 1e6).mean())
        if lv.numel()
        else 0.0,
    }


def _quantile_diag(w: torch.Tensor, valid: torch.Tensor) -> dict[str, float]:
    """`w_d_q05` … `w_d_q95`: quantiles of w_d over the valid steps only."""
    qs = masked_quantiles(w, valid, W_D_QUANTILES)
    return {f"w_d_q{round(q * 100):02d}": v for q, v in qs.items()}


@dataclass
class DRAEMBConfig(DRAEConfig):
    """Keys under `target:` for `drae-mb` (ours, beyond the paper): DRaE's keys, with the
    between-task kernel by default (the paper's kernel puts w_d at ρ_l, docs/design.md)."""

    name: str = "drae-mb"
    kernel: str = "between-task"


class DRAEMBTarget(RecursiveTarget):
    """`drae-mb` (ours, not the paper's): r_j + γ[V̄(ŝ'_j) + w_d (V_DR(s') − V̄(s'))].

    ŝ'_j is p_ψ^j's mean next state. Where w_d → 0 (s' unlikely under task j) the target is
    a one-step model-based target instead of DRaE's bootstrap shrunk towards 0; with w_d = 1
    and ŝ'_j = s' it is DRaE's target. V_DR is DRaE's recursion with the same weights.
    """

    Config: ClassVar[type] = DRAEMBConfig
    name = "drae-mb"
    weight_kind = "drae"
    needs_model_next = True

    def _critic_targets(
        self, p: PreparedWindows, nxt: torch.Tensor, windows: TransferWindows, gamma: float
    ) -> torch.Tensor:
        model_next = windows.v_target_model_next
        if model_next is None:
            raise ValueError("drae-mb needs V̄ at the model's next state (v_target_model_next)")
        v_model = torch.where(p.valid, torch.as_tensor(model_next).to(p.reward), 0.0)
        return model_based_targets(p.reward, p.w_d, nxt, p.v_target_next, v_model, gamma, p.done)


# mypy checks these built-ins against the protocol in drat_cli.api (`make lint` fails on a drift)
_: tuple[type[ValueTarget], ...] = (DRTarget, DRAETarget, DRAEMBTarget)
