"""MQL's propensity weights: a logistic classifier between the new task's snapshot and the
meta-training data, turned into β(x) ≈ p_new(x) / p_meta(x) (docs/design.md, "The MQL base").

Labels: snapshot −1, meta-training samples +1, so the fitted f(x) = wᵀx + b estimates
log [n_meta p_meta(x) / (n_new p_new(x))] and β = exp(−f). The reference code uses
exp(−f) as it is, which carries the class prior n_new / n_meta; `prior_correction` adds
log(n_meta / n_new) back to −f first, so β estimates the density ratio itself.
scikit-learn is imported here only, when a classifier is first fitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

EXTRA_MESSAGE = (
    "the mql base fits its propensity classifier with scikit-learn's LogisticRegression, and "
    "scikit-learn is not installed in this environment. Install the extra that brings it, "
    "`pip install 'drat-cli[mql]'` (or `pip install -e '.[mql]'` in a checkout; `make install` "
    "installs the dev extra, which includes it), then run again; the other bases do not "
    "need it."
)

BETA_FLOOR = 0.1  # β below this is set to 0 (the reference code's numerical guard)


class MissingExtraError(ValueError):
    """scikit-learn is missing (a ValueError: the run is refused before anything is written)."""


def require_sklearn() -> type:
    """scikit-learn's LogisticRegression, or a clear error naming the `[mql]` extra."""
    try:
        from sklearn.linear_model import LogisticRegression
    except ImportError:
        raise MissingExtraError(EXTRA_MESSAGE) from None
    return LogisticRegression


@dataclass
class Classifier:
    """The fitted linear logit f(x) = x·coef + intercept and what it was fitted on."""

    coef: np.ndarray  # [D]
    intercept: float
    n_new: int
    n_meta: int
    accuracy: float  # on its own training data (the reference code's diagnostic)

    def logit(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64) @ self.coef + self.intercept


def fit_classifier(x_new: np.ndarray, x_meta: np.ndarray, C: float, max_iter: int) -> Classifier:
    """Logistic regression (lbfgs, inverse regularisation C) of meta (+1) against new (−1)."""
    logistic = require_sklearn()
    x = np.concatenate([x_new, x_meta]).astype(np.float64)
    y = np.concatenate([-np.ones(len(x_new)), np.ones(len(x_meta))])
    model = logistic(solver="lbfgs", C=float(C), max_iter=int(max_iter)).fit(x, y)
    return Classifier(
        coef=np.asarray(model.coef_[0], dtype=np.float64),
        intercept=float(model.intercept_[0]),
        n_new=len(x_new),
        n_meta=len(x_meta),
        accuracy=float(model.score(x, y)),
    )


def propensity(
    clf: Classifier,
    x: np.ndarray,
    beta_clip: float,
    prior_correction: bool = False,
    normalized: bool = False,
) -> torch.Tensor:
    """β for the samples `x[n, D]`: exp(−max(f, −beta_clip)), values below 0.1 set to 0.

    `prior_correction` (ours): f − log(n_meta / n_new) in place of f, so β estimates
    p_new / p_meta rather than that times n_new / n_meta. `normalized` (the reference
    class's default, off in its scripts): β min-max rescaled into [min p, max p] of the
    classifier's probability of the new class on these samples."""
    raw = clf.logit(x)
    f = raw - math.log(clf.n_meta / clf.n_new) if prior_correction else raw
    beta = np.exp(-np.maximum(f, -float(beta_clip)))
    beta[beta < BETA_FLOOR] = 0.0
    if normalized:
        p_new = 1.0 / (1.0 + np.exp(raw))  # the classifier's own p(new | x)
        span = beta.max() - beta.min()
        beta = (p_new.max() - p_new.min()) * (beta - beta.min()) / (span + 1e-7) + p_new.min()
    return torch.from_numpy(beta.astype(np.float32))
