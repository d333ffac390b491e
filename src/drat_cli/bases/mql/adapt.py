"""MQL's adaptation to one new task (Fakoor et al. 2020, Sec. 3; docs/design.md, "The MQL
base"), on copies of the meta-trained networks, which it never changes.

1. A propensity classifier between the snapshot (one deterministic episode on the new task,
   label −1) and `|D_new| / n_train + 2` samples of each train task's newest
   `snapshot_size` transitions (+1), on the meta-trained actor's context features (with the
   observation in front when `beta_obs_context`).
2. `snap_iters` unweighted TD3 steps on the snapshot (batches of its size, drawn with
   replacement), without the proximal term.
3. `main_snap_iters` TD3 steps on pooled meta-training batches of `sample_mult · batch_size`,
   each sample's losses weighted by β, plus `prox_coef`·‖θ − θ_meta‖² for actor and critic.
Both phases use fresh Adam optimisers at `adapt_lr`. The copies, the batches and β live on
the meta-trained networks' device; the classifier (scikit-learn) fits on the host.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from drat_cli.bases.mql import history as hist
from drat_cli.bases.mql.networks import Actor, Nets
from drat_cli.bases.mql.propensity import fit_classifier, propensity
from drat_cli.bases.mql.td3 import TD3
from drat_cli.buffers import TaskBuffers
from drat_cli.device import to_device


@dataclass(frozen=True)
class AdaptSettings:
    history_length: int
    batch_size: int
    sample_mult: int
    snap_iters: int
    main_snap_iters: int
    snapshot_size: int
    lam_csc: float
    classifier_max_iter: int
    beta_clip: float
    beta_obs_context: bool
    beta_prior_correction: bool
    normalized_beta: bool
    beta_features: str  # "meta": the classifier's own features; "adapted": the reference's
    prox_coef: float
    adapt_lr: float
    discount: float
    tau: float
    policy_noise: float
    noise_clip: float
    policy_freq: int


def features(actor: Actor, batch: hist.Batch, with_obs: bool) -> np.ndarray:
    """The classifier's inputs: the actor's context of each sample's window, the
    observation in front when `with_obs`."""
    with torch.no_grad():
        ctx = actor.context(batch.history)
        x = torch.cat([batch.obs, ctx], -1) if with_obs else ctx
    return x.cpu().numpy()


def adapt(
    meta: Nets,
    snapshot: TaskBuffers,
    replay: TaskBuffers,
    train_ids: np.ndarray,
    s: AdaptSettings,
    generator: torch.Generator,
) -> tuple[Nets, dict[str, float]]:
    """Networks adapted to the task whose episode is task 0 of `snapshot`, and diagnostics."""
    H = s.history_length
    dev = meta.device
    nets = meta.copy()
    td3 = TD3(nets, s.adapt_lr, s.discount, s.tau, s.policy_noise, s.noise_clip, s.policy_freq)
    new = to_device(hist.draw_all(snapshot, 0, H), dev)
    per_task = len(new) // len(train_ids) + 2
    old = to_device(
        hist.draw_recent(replay, train_ids, per_task, s.snapshot_size, generator, H), dev
    )
    clf = fit_classifier(
        features(meta.actor, new, s.beta_obs_context),
        features(meta.actor, old, s.beta_obs_context),
        s.lam_csc,
        s.classifier_max_iter,
    )
    single = td3.train(
        s.snap_iters,
        lambda: to_device(hist.draw_task(snapshot, 0, len(new), generator, H), dev),
        generator,
    )
    feature_actor = meta.actor if s.beta_features == "meta" else nets.actor
    betas: list[torch.Tensor] = []

    def beta(batch: hist.Batch) -> torch.Tensor:
        x = features(feature_actor, batch, s.beta_obs_context)
        b = propensity(clf, x, s.beta_clip, s.beta_prior_correction, s.normalized_beta)
        betas.append(b)
        return b.to(dev)

    main = td3.train(
        s.main_snap_iters,
        lambda: to_device(
            hist.draw_pooled(replay, train_ids, s.sample_mult * s.batch_size, generator, H), dev
        ),
        generator,
        beta=beta,
        prox=(meta.actor, meta.critic, s.prox_coef),
    )
    all_beta = torch.cat(betas) if betas else torch.zeros(0)
    info = {
        "classifier_accuracy": clf.accuracy,
        "classifier_samples_new": float(clf.n_new),
        "classifier_samples_meta": float(clf.n_meta),
        "beta_mean": float(all_beta.mean()) if len(all_beta) else float("nan"),
        "beta_frac_zero": float((all_beta == 0).float().mean()) if len(all_beta) else 0.0,
        "snap_loss_critic": single["critic"],
        "loss_critic": main["critic"],
        "loss_actor": main["actor"],
        "prox_critic": main["prox_critic"],
        "prox_actor": main["prox_actor"],
    }
    return nets, info
