"""DRaT's sample transfer as one component any base can use (docs/design.md, data flow).

Once per iteration, after collection, `prepare` fits the dynamics ensemble p_ψ on every
train task's own data (newest 10 % held out), asks the relabeler for D_j, has the value
target weigh the transitions (w_d) and keeps the result as the iteration's transfer set.
Then, for every gradient step, `critic_rows` samples windows of it for the meta-batch
slots, evaluates them with the base's WindowCritic under each slot's latent z (the target
task's), and returns the transferred critic rows with their targets. `end_iteration`
averages the targets' diagnostics, measures value errors on transferred trajectories and
moves ρ_l (Alg. 1 line 13). `transform_batch` lets a hindsight relabeler (HTR) rewrite a
freshly drawn meta-batch. A MOVE relabeler (HFR, `relabel.move=true`) builds no transfer
set: `prepare` moves the episodes it names to their new tasks in the store
(`TaskBuffers.move_episodes`), where they are ordinary data of the new task from then on,
and the value target has nothing to weigh. The initial collection never moves (a base says
where it ends, `initial_collection_done`): HFR's code stores it unrelabelled, and it keeps
every task's replay buffer from ever being emptied by moves.

The component never sees the base: it is given the one trajectory store (the replay
buffers), the base's WindowCritic and the base's random streams, and gives back tensors.

Devices (`run.device`, the base's `device`): p_ψ fits and predicts there, the weights are
computed there, and the windows drawn for a meta-batch move there before the critic
evaluates them, so the value targets compute there and the critic rows come back there.
The iteration's transfer set itself stays on the host, where windows are drawn (numpy
indexing from the base's generators); on the CPU every step is what it was before.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from drat_cli import discovery
from drat_cli.api import (
    Batch,
    Relabeler,
    TaskFamily,
    TransferBatch,
    TransferMode,
    TransferRows,
    ValueTarget,
    WindowCritic,
    optional_member,
)
from drat_cli.buffers import TaskBuffers
from drat_cli.device import to_device
from drat_cli.targets.classifier import TransitionClassifier
from drat_cli.targets.estimators import ROW_WEIGHT_MAX, rho_l_update, slot_row_weights
from drat_cli.transfer.batch_check import batch_problems, refusal
from drat_cli.transfer.diagnostics import diagnostic_floats
from drat_cli.transfer.dynamics import DynamicsEnsemble
from drat_cli.transfer.settings import TransferSettings
from drat_cli.transfer.windows import TransferSet, evaluate_windows, sample_budget_windows

# what fit_dynamics logs every iteration (under dynamics/)
DYNAMICS_METRICS = (
    "heldout_nll_mean",
    "heldout_nll_worst",
    "nll_train",
    "nll_first",
    "nll_last",
    "steps",
    "best_step_mean",
    "frac_members_stopped_early",
)
# training transitions per task (the newest of the training split) nll_train is measured on
NLL_TRAIN_ROWS = 2048

# the transfer's own diagnostics worth a sweep panel (the paper's Figs. 4–5): key -> title
PLOTS = {
    "diag/value_error_dr": "|mean V_DR − MC return|",
    "diag/value_error_v": "|mean V − MC return|",
    "diag/value_bias_dr": "mean V_DR − MC return (signed)",
    "diag/value_bias_v": "mean V − MC return (signed)",
}


class SampleTransfer:
    """The relabeler, the value target, p_ψ and ρ_l of one run, behind four calls."""

    plots = PLOTS

    def __init__(
        self,
        relabeler: Relabeler,
        target: ValueTarget,
        family: TaskFamily,
        settings: TransferSettings,
        generator: torch.Generator,
        device: torch.device | str = "cpu",
    ) -> None:
        self.relabeler = relabeler
        self.device = torch.device(device)
        self.target = target
        self.family = family
        self.settings = settings
        self.mode = TransferMode(relabeler.mode)
        self.horizon = max(1, min(int(target.horizon), int(family.max_path_length)))
        self.n_tasks = len(family.tasks)
        self.dynamics: DynamicsEnsemble | None = None
        if self.mode is TransferMode.TRANSFER and target.needs_dynamics:
            self.dynamics = DynamicsEnsemble(
                n_tasks=len(family.train_ids),
                obs_dim=family.obs_dim,
                action_dim=family.action_dim,
                hidden=tuple(int(h) for h in settings.dynamics_hidden),
                shared=bool(settings.dynamics_shared),
                generator=generator,
                device=self.device,
            )
        # `kernel: classifier`: the task classifiers, refitted every iteration (no state)
        self.classifier: TransitionClassifier | None = None
        needs_classifier = bool(optional_member(target, ValueTarget, "needs_classifier"))
        if self.dynamics is not None and needs_classifier:
            cfg = getattr(target, "cfg", None)
            self.classifier = TransitionClassifier(
                n_tasks=len(family.train_ids),
                obs_dim=family.obs_dim,
                action_dim=family.action_dim,
                hidden=tuple(int(h) for h in getattr(cfg, "classifier_hidden", (64, 64))),
                noise=float(getattr(cfg, "classifier_noise", 0.1)),
                max_log_w=float(getattr(cfg, "classifier_max_log_w", 3.0)),
                device=self.device,
            )
        # `bandwidth: model_rmse`: p_ψ's held-out RMSE is measured after every fit
        self.measure_rmse = bool(optional_member(target, ValueTarget, "needs_heldout_rmse"))
        self.reward_model_scored = False  # whether r̂_j scored ŝ'_j (model_rewards)
        self.rho_l = 0.0
        self.first_movable = 0  # MOVE: episodes with smaller ids (the initial data) stay home
        self.transfer_set: TransferSet | None = None
        self._weight_diag: dict[str, float] = {}
        # the target's declared diagnostics (of `targets` and `dynamics_weights`), and the
        # undeclared ones already warned about
        self.declared = frozenset(target.metrics)
        self._warned: set[str] = set()
        self._diag_sums: dict[str, float] = {}
        self._diag_count = 0
        self._rho_var: list[torch.Tensor] = []  # this iteration's ρ_var terms and masks
        self._rho_kept: list[torch.Tensor] = []

    def initial_collection_done(self, store: TaskBuffers) -> None:
        """The base's initial collection is in `store`: in MOVE mode its episodes never move."""
        self.first_movable = int(store.n_episodes)

    # -- once per iteration, after collection (Alg. 1 lines 7–10) ------------------------
    def prepare(
        self,
        store: TaskBuffers,
        critic: WindowCritic,
        rng: np.random.Generator,
        generator: torch.Generator,
        task_ids: np.ndarray | None = None,
    ) -> dict[str, float]:
        """Fit p_ψ, select D_j for every train task, weigh it: the iteration's transfer set.

        `task_ids` (default: every train task) are the target tasks D_j is selected for: an
        on-policy base (`maml`) passes its meta-batch, whose data alone is in the store.
        p_ψ is fitted on every train task's data all the same (tasks without data in the
        store leave their member untouched). MOVE: move the selected episodes in `store`
        instead (no transfer set); `transfer/trajectories` counts the episodes moved."""
        self.transfer_set = None
        if self.mode is TransferMode.NONE:
            return {}
        out: dict[str, float] = {}
        if self.dynamics is not None:
            out.update(self.fit_dynamics(store, generator))
            if self.classifier is not None:
                out.update(self.fit_classifier(store, generator))
        family = self.family
        targets = family.train_ids if task_ids is None else np.asarray(task_ids, dtype=np.int64)
        batch = self.relabeler.select(family, store, targets, rng, critic)
        if batch is not None and len(batch):
            self.check_batch(batch)
        if batch is None or len(batch) == 0:
            out["transfer/trajectories"] = 0.0
            return out
        if self.mode is TransferMode.MOVE:
            if batch.episode is None:
                raise ValueError(
                    f"relabeler {self.relabeler.name} moves episodes: its TransferBatch must "
                    "name them (episode)."
                )
            go = np.flatnonzero(batch.episode >= self.first_movable)
            moved = store.move_episodes(
                batch.episode[go],
                batch.target_task[go],
                {"reward": batch.reward[go], "dense_reward": batch.dense_reward[go]},
            )
            out["transfer/trajectories"] = float(moved)
            return out
        out["transfer/trajectories"] = float(len(batch))
        if self.mode is TransferMode.HINDSIGHT:
            return out  # the relabeler keeps its pool and rewrites batches when drawn
        dev = self.device
        w_d, weight_diag = self.target.dynamics_weights(
            torch.as_tensor(batch.source_task).to(dev),
            torch.as_tensor(batch.target_task).to(dev),
            torch.as_tensor(batch.obs, dtype=torch.float32).to(dev),
            torch.as_tensor(batch.action, dtype=torch.float32).to(dev),
            torch.as_tensor(batch.next_obs, dtype=torch.float32).to(dev),
            self.dynamics,
            self.rho_l,
            valid=torch.as_tensor(batch.valid, dtype=torch.bool).to(dev),
        )
        self._weight_diag = self.diagnostics(weight_diag, "dynamics_weights")
        # the transfer set lives on the host, where windows are drawn
        self.transfer_set = TransferSet.from_batch(batch, self.n_tasks, w_d.cpu())
        if self.target.needs_model_next:
            self.transfer_set.data["model_next_obs"] = self.model_next_obs(self.transfer_set)
            self.transfer_set.data.update(self.model_rewards(batch, self.transfer_set))
            # logged as target/reward_model_scored: 1 where r̂_j scores ŝ'_j, 0 where r_j stands in
            self._weight_diag["reward_model_scored"] = float(self.reward_model_scored)
        return out

    def diagnostics(self, values: dict[str, Any], where: str) -> dict[str, float]:
        """The value target's diagnostics as floats (drat_cli.transfer.diagnostics)."""
        return diagnostic_floats(values, where, str(self.target.name), self.declared, self._warned)

    def check_batch(self, batch: TransferBatch) -> None:
        """Refuse (PluginError naming the relabeler) a batch of the wrong shapes, dtypes,
        non-finite values or task ids, before anything is trained on it."""
        problems = batch_problems(batch, self.family, self.family.train_ids)
        if problems:
            name = str(self.relabeler.name)
            raise discovery.PluginError(refusal(discovery.label("relabelers", name), problems))

    def model_rewards(self, batch: TransferBatch, ts: TransferSet) -> dict[str, torch.Tensor]:
        """r̂_j `[M, T]`: task j's reward (and dense reward) of (s_t, a_t, ŝ'_j), the fields
        `model_reward` and `model_dense_reward` of the transfer set (dr2's reward).

        The model predicts observations; the family's reward reads its simulator state. Where
        the two are the same (state_dim = obs_dim and the stored states equal the
        observations, as in the point families), ŝ'_j is scored by the family's reward
        under each row's target task. Elsewhere (the locomotion families' reward reads x,
        which their observation drops) the relabelled r_j(t) stands in: those rewards read
        s' only through quantities the model does not predict. Padded steps get 0."""
        order = np.argsort(batch.target_task, kind="stable")
        valid = ts.data["valid"].numpy()
        state = np.asarray(batch.state, dtype=np.float64)[order]
        obs = np.asarray(batch.obs, dtype=np.float64)[order]
        family = self.family
        scoreable = (
            int(family.state_dim) == int(family.obs_dim)
            and state.shape == obs.shape
            and bool(np.allclose(state[valid], obs[valid], rtol=1e-5, atol=1e-5))
        )
        self.reward_model_scored = scoreable
        if not scoreable:
            return {
                "model_reward": ts.data["reward"],
                "model_dense_reward": ts.data["dense_reward"],
            }
        pred = ts.data["model_next_obs"].numpy().astype(np.float64)
        nxt = np.where(valid[..., None], pred, np.asarray(batch.next_state, np.float64)[order])
        ids = ts.target_task.numpy()[:, None]
        action = np.asarray(batch.action, dtype=np.float64)[order]
        out = {}
        for name, dense in (("model_reward", False), ("model_dense_reward", True)):
            r = np.asarray(family.reward(ids, state, action, nxt, dense=dense), np.float64)
            r = np.where(valid, np.broadcast_to(r, valid.shape), 0.0)
            out[name] = torch.from_numpy(r).float()
        return out

    def model_next_obs(self, ts: TransferSet) -> torch.Tensor:
        """ŝ'_j `[M, T, obs_dim]`: p_ψ^j's mean next state of every transferred step under its
        target task j (drae-mb's model-based part); padded steps keep their own s'."""
        assert self.dynamics is not None
        data = ts.data
        valid = data["valid"][..., None]
        obs = torch.where(valid, data["obs"], 0.0)
        act = torch.where(valid, data["action"], 0.0)
        pred = self.dynamics.predict_next_obs(ts.target_task, obs, act).to(data["next_obs"])
        return torch.where(valid, pred, data["next_obs"])

    def fit_dynamics(self, store: TaskBuffers, generator: torch.Generator) -> dict[str, float]:
        """Train p_ψ^k on task k's own replay data for every train task (one batched model).

        The newest 10 % of each task's data is held out: training stops early on it
        (`dynamics_patience` > 0, `DynamicsEnsemble.fit`), and the held-out NLL per task of
        the final model (normalised space, nats per transition) is reported as its mean and
        worst task; `dynamics/nll_train` is the final model's mean NLL on the newest
        NLL_TRAIN_ROWS transitions of each task's training split (to compare with it).
        """
        assert self.dynamics is not None
        s = self.settings
        names = ("obs", "action", "next_obs")
        fit, held, views, cut = self._split(store)
        out = self.dynamics.fit(
            fit["obs"],
            fit["action"],
            fit["next_obs"],
            steps=int(s.dynamics_train_steps),
            batch_size=int(s.dynamics_batch_size),
            generator=generator,
            heldout=(held["obs"], held["action"], held["next_obs"]),
            eval_every=int(s.dynamics_eval_every),
            patience=int(s.dynamics_patience),
        )
        recent = {
            key: [v[key][max(0, n - NLL_TRAIN_ROWS) : n] for v, n in zip(views, cut, strict=True)]
            for key in names
        }
        with torch.no_grad():
            nll = self.dynamics.heldout_nll(held["obs"], held["action"], held["next_obs"])
            nll_train = self.dynamics.heldout_nll(
                recent["obs"], recent["action"], recent["next_obs"]
            )
        nll = nll[torch.isfinite(nll)]
        if nll.numel():
            out["dynamics/heldout_nll_mean"] = float(nll.mean())
            out["dynamics/heldout_nll_worst"] = float(nll.max())
        nll_train = nll_train[torch.isfinite(nll_train)]
        if nll_train.numel():
            out["dynamics/nll_train"] = float(nll_train.mean())
        if self.measure_rmse:
            rmse = self.dynamics.heldout_rmse_per_dim(held["obs"], held["action"], held["next_obs"])
            self.dynamics.heldout_rmse = rmse
            finite = rmse[torch.isfinite(rmse)]
            if finite.numel():
                out["dynamics/heldout_rmse_mean"] = float(finite.mean())
        return out

    def _split(
        self, store: TaskBuffers
    ) -> tuple[dict[str, list[Any]], dict[str, list[Any]], list[dict[str, Any]], list[int]]:
        """Every train task's own data, split into training and the newest 10 % held out."""
        names = ("obs", "action", "next_obs")
        views = [store.task_view(int(k), names) for k in self.family.train_ids]
        cut = [len(v["obs"]) - max(1, len(v["obs"]) // 10) for v in views]
        fit = {key: [v[key][:n] for v, n in zip(views, cut, strict=True)] for key in names}
        held = {key: [v[key][n:] for v, n in zip(views, cut, strict=True)] for key in names}
        return fit, held, views, cut

    def fit_classifier(self, store: TaskBuffers, generator: torch.Generator) -> dict[str, float]:
        """Refit the task classifiers (`kernel: classifier`) on the train tasks' own data,
        with p_ψ's split (newest 10 % held out, early stopping), and hand them to the
        target through the dynamics model (`dynamics.classifier`)."""
        assert self.classifier is not None and self.dynamics is not None
        cfg = getattr(self.target, "cfg", None)
        fit, held, _, _ = self._split(store)
        diag = self.classifier.fit(
            fit["obs"],
            fit["action"],
            fit["next_obs"],
            generator,
            heldout=(held["obs"], held["action"], held["next_obs"]),
            steps=int(getattr(cfg, "classifier_steps", 1000)),
            batch_size=int(getattr(cfg, "classifier_batch_size", 128)),
            lr=float(getattr(cfg, "classifier_lr", 1e-3)),
            eval_every=int(getattr(cfg, "classifier_eval_every", 25)),
            patience=int(getattr(cfg, "classifier_patience", 4)),
        )
        self.dynamics.classifier = self.classifier
        return {f"dynamics/{k}": v for k, v in diag.items()}

    # -- every gradient step -------------------------------------------------------------
    def transform_batch(
        self, context: Batch, batch: Batch, rng: np.random.Generator, generator: torch.Generator
    ) -> None:
        """Let the relabeler rewrite a freshly drawn meta-batch (HTR's hindsight slots)."""
        if self.mode is TransferMode.HINDSIGHT:
            self.relabeler.transform_batch(context, batch, rng, generator)

    def critic_rows(
        self,
        slot_tasks: np.ndarray,
        z: torch.Tensor,
        critic: WindowCritic,
        rng: np.random.Generator,
    ) -> TransferRows | None:
        """Transferred critic rows for the meta-batch slots of tasks `slot_tasks[S]`, whose
        latents are `z[S]` (detached): windows of D_j land on the slots of task j, are
        evaluated under that slot's z, and carry the value target's targets. The windows
        are drawn on the host and moved to the component's device, where the targets are
        computed and the rows are returned."""
        ts = self.transfer_set
        if ts is None or len(ts) == 0:
            return None
        budget = int(self.settings.batch_size)
        win, slots, rows = sample_budget_windows(
            ts, slot_tasks, budget, self.horizon, rng, self.settings.window_starts
        )
        if len(slots) == 0:
            return None
        dev = self.device
        win, slots = to_device(win, dev), slots.to(dev)
        w = evaluate_windows(
            critic,
            win,
            z.to(dev)[slots],
            self.target.needs_critic,
            ts.source_task[rows].to(dev),
            ts.target_task[rows].to(dev),
        )
        out = self.target.targets(w, float(critic.discount), self.rho_l)
        diag = {**self.diagnostics(out.diagnostics, "targets"), **self._weight_diag}
        for k, v in diag.items():
            self._diag_sums[f"target/{k}"] = self._diag_sums.get(f"target/{k}", 0.0) + v
        self._diag_count += 1
        if out.rho_var is not None and out.rho_var_kept is not None:
            self._rho_var.append(out.rho_var)
            self._rho_kept.append(out.rho_var_kept)
        valid = w.valid
        row_slot = slots[:, None].expand(valid.shape)[valid]
        weight = None
        row_weights = getattr(out, "row_weights", None)
        if row_weights is not None:  # `weighting: loss`: w_d / mean_slot(w_d), clipped
            weight = slot_row_weights(torch.as_tensor(row_weights)[valid], row_slot)
            at_max = float((weight >= ROW_WEIGHT_MAX).float().mean()) if weight.numel() else 0.0
            extra = {"row_weight_frac_at_max": at_max}
            for k, v in extra.items():
                self._diag_sums[f"target/{k}"] = self._diag_sums.get(f"target/{k}", 0.0) + v
        return TransferRows(
            obs=win["obs"][valid],
            action=win["action"][valid],
            slot=row_slot,
            target=out.targets[valid],
            pre_tanh_action=win["pre_tanh_action"][valid],
            behaviour_logp=win["behaviour_logp"][valid],
            value=w.v[valid],
            weight=weight,
        )

    # -- end of the iteration (Alg. 1 line 13) -------------------------------------------
    def end_iteration(self, critic: WindowCritic, rng: np.random.Generator) -> dict[str, float]:
        """The iteration's diagnostics; ρ_l = mean clip(ρ_var, 0, 1) for DRaE's weights."""
        out: dict[str, float] = {}
        if self._diag_count:
            out.update({k: v / self._diag_count for k, v in self._diag_sums.items()})
        self._diag_sums, self._diag_count = {}, 0
        if self.transfer_set is not None:
            out.update(self.value_errors(critic, rng))
        if self.target.needs_critic and self.mode is not TransferMode.MOVE:
            mean = rho_l_update(self._rho_var, self._rho_kept)
            ends = {"rho_var_count": float(sum(int(m.sum()) for m in self._rho_kept))}
            ends["rho_l"] = self.rho_l
            if mean is not None:  # no transferred transition this iteration: nothing to report
                ends["rho_var_mean"] = mean
                if self.target.updates_rho_l:
                    # `target.rho_l: mean` (drae): the paper's unclipped mean of ρ_var; the
                    # target clamps it to [0, 1] where it is used as w_d's lower clip
                    mode = str(optional_member(self.target, ValueTarget, "rho_l_mode"))
                    if mode == "mean":
                        mean = rho_l_update(self._rho_var, self._rho_kept, clip=False)
                        assert mean is not None
                    self.rho_l = ends["rho_l"] = mean
            out.update({f"target/{k}": v for k, v in ends.items()})
        self._rho_var, self._rho_kept = [], []
        return out

    def value_errors(self, critic: WindowCritic, rng: np.random.Generator) -> dict[str, float]:
        """mean V̂ − mean Monte-Carlo return at trajectory starts of transferred data:
        signed (`diag/value_bias_*`, positive: V̂ overestimates) and its magnitude
        (`diag/value_error_*`, as logged before the signed keys existed).

        The paper's Figs. 4–5: for V_DR (the target's recursion over whole trajectories)
        and for the plain critic V, both under the target task's latent and reward. The
        Monte-Carlo return is the discounted sum of the relabelled rewards r_j along the
        stored trajectory: the behaviour policy's return under the *source* task's
        dynamics, cut at the trajectory's end, not V_j^π (`drat estimate` measures the
        targets against V_j^π, docs/estimate.md).
        """
        ts = self.transfer_set
        assert ts is not None
        m = min(int(self.settings.value_error_rows), len(ts))
        rows = torch.from_numpy(rng.choice(len(ts), size=m, replace=False))
        T = ts.data["valid"].shape[1]
        dev = self.device
        win = to_device({name: t[rows] for name, t in ts.data.items()}, dev)
        win["w_d"] = ts.w_d[rows].to(dev)
        targets = ts.target_task[rows].numpy()
        source, target = ts.source_task[rows].to(dev), ts.target_task[rows].to(dev)
        with torch.no_grad():
            z = critic.infer_z(targets).to(dev)
            w = evaluate_windows(critic, win, z, True, source, target)
        gamma = float(critic.discount)
        disc = gamma ** torch.arange(T, dtype=torch.float32, device=dev)
        mc = (w.reward * w.valid * disc).sum(-1)
        bias_v = float(w.v[:, 0].mean() - mc.mean())
        out = {"diag/value_error_v": abs(bias_v), "diag/value_bias_v": bias_v}
        values = self.target.values(w, gamma)
        if values is not None:
            v_dr = values[:, 0]
            bias_dr = float(v_dr.mean() - mc.mean())
            out["diag/value_error_dr"] = abs(bias_dr)
            out["diag/value_bias_dr"] = bias_dr
        return out

    # -- checkpoints ---------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The relabeler's and the target's state, ρ_l, the iteration's ρ_var terms so far and
        p_ψ with its optimiser."""
        state: dict[str, Any] = {
            "relabeler": self.relabeler.state_dict(),
            "target": self.target.state_dict(),
            "rho_l": self.rho_l,
            "first_movable": self.first_movable,
            "rho_var": list(self._rho_var),
            "rho_var_kept": list(self._rho_kept),
        }
        if self.dynamics is not None:
            state["dynamics"] = self.dynamics.state_dict()
            state["dynamics_optim"] = self.dynamics.optimizer.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.relabeler.load_state_dict(state["relabeler"])
        self.target.load_state_dict(state["target"])
        self.rho_l = float(state["rho_l"])
        self.first_movable = int(state.get("first_movable", 0))  # older checkpoints: 0
        self._rho_var = list(_tensors(state["rho_var"]))
        self._rho_kept = list(_tensors(state["rho_var_kept"]))
        if self.dynamics is not None:
            self.dynamics.load_state_dict(state["dynamics"])
            self.dynamics.optimizer.load_state_dict(state["dynamics_optim"])


def _tensors(x: Sequence[torch.Tensor]) -> Sequence[torch.Tensor]:
    return [torch.as_tensor(t) for t in x]
