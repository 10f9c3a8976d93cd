"""Bandwidth rules.

The paper's bandwidth ``h`` is the diagonal of H = h I, a *variance* (kernel std sqrt(h)).
Rules here return ``h1`` (with the estimator's defaults ``h2 = h1`` and ``h3`` from
:func:`ckil.density.ckde.default_h3`).

* ``paper``: Table 1 of the paper, per environment and number of trajectories tau. A tau
  between table rows takes the nearest row at or below it.
* ``scott`` / ``silverman``: rules of thumb for standardised states in ``m`` dimensions,
  ``sigma = n^(-1/(m+4))`` (Scott) or ``(4/(m+2))^(1/(m+4)) n^(-1/(m+4))`` (Silverman),
  ``h = sigma^2``.
* ``cv``: maximise the held-out log-likelihood of T-hat(s' | s, a) over a grid of multiples of
  the Scott value, 2^-10 .. 2 (likelihood cross-validation on a random 20% of the tuples).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ckil.errors import ConfigError

PAPER_H1: dict[str, dict[int, float]] = {
    "Acrobot-v1": {1: 0.1, 3: 0.05, 7: 0.01, 10: 0.008, 15: 0.005},
    "CartPole-v1": {1: 0.01, 3: 0.005, 7: 0.001, 10: 0.0008, 15: 0.0001},
    "LunarLander-v3": {1: 0.009, 3: 0.005, 7: 0.0005, 10: 0.00008, 15: 0.00005},
}

CV_FACTORS: tuple[float, ...] = tuple(2.0**e for e in range(-10, 2))

__all__ = ["PAPER_H1", "paper_h1", "rule_of_thumb", "select_bandwidth_cv"]


def paper_h1(env_id: str | None, tau: int) -> float:
    """h1 from the paper's Table 1 (LunarLander-v2 there is LunarLander-v3 here)."""
    if env_id not in PAPER_H1:
        raise ConfigError(
            f"bandwidth 'paper' is defined only for {', '.join(PAPER_H1)} (data from {env_id!r}); "
            "choose another bandwidth rule or set h1"
        )
    table = PAPER_H1[env_id]
    rows = [t for t in sorted(table) if t <= max(int(tau), 1)]
    return table[rows[-1] if rows else min(table)]


def rule_of_thumb(n: int, m: int, rule: str = "scott") -> float:
    """h (a variance) for ``n`` standardised points in ``m`` dimensions."""
    if n < 1 or m < 1:
        raise ConfigError(f"rule of thumb needs n >= 1 and m >= 1, got n={n}, m={m}")
    if rule == "scott":
        sigma = n ** (-1.0 / (m + 4))
    elif rule == "silverman":
        sigma = (4.0 / (m + 2)) ** (1.0 / (m + 4)) * n ** (-1.0 / (m + 4))
    else:
        raise ConfigError(f"unknown rule of thumb {rule!r}; use scott or silverman")
    return float(sigma**2)


def select_bandwidth_cv(
    states: np.ndarray,
    actions: np.ndarray,
    next_states: np.ndarray,
    next_actions: np.ndarray,
    *,
    n_actions: int,
    action_kernel: str = "indicator",
    normalize: bool = True,
    factors: tuple[float, ...] = CV_FACTORS,
    holdout: float = 0.2,
    max_test: int = 2000,
    max_train: int = 5000,
    seed: int = 0,
) -> tuple[float, dict[str, Any]]:
    """Likelihood cross-validation of T-hat: returns (h1, details with the grid and scores).

    Held-out tuples whose action never occurs in the training part are skipped (with an
    indicator kernel their T-hat is undefined). With more than ``max_train`` training tuples
    the search runs on a random ``max_train`` of them and the chosen h is carried to the full
    size with Scott's rate, ``h * (n_train / max_train)^(-2/(m+4))``.
    """
    from ckil.density.ckde import ConditionalKDE

    n, m = states.shape
    if n < 10:
        raise ConfigError(f"bandwidth 'cv' needs at least 10 tuples, got {n}; use scott or set h1")
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    n_test = max(2, min(round(holdout * n), max_test))
    test, train = perm[:n_test], perm[n_test:]
    n_train_full = len(train)
    train = train[:max_train]
    base = rule_of_thumb(len(train), m, "scott")
    grid = [base * f for f in factors]
    present = (
        np.isin(actions[test], actions[train])
        if action_kernel == "indicator"
        else np.ones(n_test, bool)
    )
    test = test[present]
    scores = []
    for h in grid:
        kde = ConditionalKDE(h, action_kernel=action_kernel, normalize=normalize, backend="dense")
        kde.fit(states[train], actions[train], next_states[train], next_actions[train], n_actions)
        ll = kde.log_transition_density(states[test], actions[test], next_states[test])
        scores.append(float(np.mean(ll)) if np.all(np.isfinite(ll)) else -math.inf)
    best = int(np.argmax(scores))
    rescale = (n_train_full / len(train)) ** (-2.0 / (m + 4))
    details = {
        "grid": grid,
        "mean_loglik": scores,
        "n_train": len(train),
        "n_test": int(test.size),
        "rescale": rescale,
    }
    return grid[best] * rescale, details
