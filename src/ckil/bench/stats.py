"""Reliable aggregate statistics over benchmark runs (Agarwal et al., 2021, "Deep RL at the
Edge of the Statistical Precipice"), written out in numpy so that the maths can be read here.

Scores
------
A run's score is its mean evaluation return, normalised per environment as
``(return - random) / (expert - random)`` with the expert and random levels of the
environment's ``reference`` row (so 0 is a uniformly random policy and 1 the expert pool).
Each environment is one *task*; each repeat of an (environment, τ, method) cell is one
*run* of that task.

Estimators (each a function of a list of per-task score arrays)
---------------------------------------------------------------
* **IQM**: the interquartile mean of all runs of all tasks pooled: sort the ``N`` scores,
  drop ``floor(N / 4)`` at each end, average the rest (``scipy.stats.trim_mean(x, 0.25)``,
  the definition ``rliable`` uses). Robust to the bimodal returns of τ = 1.
* **Mean**: the mean over tasks of each task's mean score.
* **Performance profile**: for each threshold ``t``, the fraction of all runs whose score
  exceeds ``t`` (``rliable``'s "score distribution").
* **Probability of improvement** ``P(X > Y)``: for each task, the probability that a
  random run of X scores higher than a random run of Y, ties counting one half (the
  Mann–Whitney U statistic divided by ``n_x n_y``), averaged over the tasks both share.
* **Paired difference**: within one cell, runs of two methods trained on the same drawn
  data (same data seed and the same drawn pool episodes) are paired; the estimate is the
  mean of the per-pair differences of return.

Confidence intervals
--------------------
95% percentile intervals of a **stratified bootstrap**: each resample draws, for every task
separately, as many runs as the task has, with replacement, and recomputes the estimator.
Two methods (probability of improvement) are resampled independently of each other; a
paired difference resamples its pairs. All randomness comes from an explicit
``numpy.random.Generator``; the same generator state gives the same intervals.

Every estimator is written once, in a *batched* form that takes per-task arrays of shape
``(B, n_task)`` (``B`` bootstrap resamples) and returns ``(B, ...)``; the point estimate is
the same function applied to the data as a batch of one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Estimate",
    "aggregate_mean",
    "iqm",
    "paired_difference",
    "performance_profile",
    "probability_of_improvement",
    "stratified_bootstrap",
]

Tasks = Sequence[np.ndarray]  # one 1-D array of run scores per task
Batched = list[np.ndarray]  # one (B, n_task) array per task


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its confidence interval (``lo``, ``hi``) at level ``level``."""

    point: float
    lo: float
    hi: float
    level: float = 0.95

    def fmt(self, nd: int = 2) -> str:
        return f"{self.point:.{nd}f} [{self.lo:.{nd}f}, {self.hi:.{nd}f}]"


# ----------------------------------------------------------------------- validation
def _tasks(tasks: Tasks | np.ndarray, what: str = "scores") -> list[np.ndarray]:
    """Per-task 1-D float arrays. A 2-D array is (runs, tasks), as in rliable."""
    if isinstance(tasks, np.ndarray):
        if tasks.ndim == 1:
            tasks = [tasks]
        elif tasks.ndim == 2:
            tasks = [tasks[:, j] for j in range(tasks.shape[1])]
        else:
            raise ValueError(f"{what}: expected a (runs, tasks) array, got shape {tasks.shape}")
    out = [np.asarray(t, dtype=np.float64).reshape(-1) for t in tasks]
    if not out:
        raise ValueError(f"{what}: no tasks")
    for j, t in enumerate(out):
        if t.size == 0:
            raise ValueError(f"{what}: task {j} has no runs")
        if not np.all(np.isfinite(t)):
            raise ValueError(f"{what}: task {j} has a non-finite score")
    return out


def _as_batch(tasks: list[np.ndarray]) -> Batched:
    return [t[None, :] for t in tasks]


# ----------------------------------------------------------- batched estimators
def _iqm_b(tasks: Batched) -> np.ndarray:
    x = np.sort(np.concatenate(tasks, axis=1), axis=1)
    n = x.shape[1]
    cut = int(0.25 * n)
    return x[:, cut : n - cut].mean(axis=1)


def _mean_b(tasks: Batched) -> np.ndarray:
    return np.mean(np.stack([t.mean(axis=1) for t in tasks], axis=1), axis=1)


def _profile_b(thresholds: np.ndarray) -> Callable[[Batched], np.ndarray]:
    def f(tasks: Batched) -> np.ndarray:
        x = np.concatenate(tasks, axis=1)
        return (x[:, :, None] > thresholds[None, None, :]).mean(axis=1)

    return f


def _poi_b(n_tasks: int) -> Callable[[Batched, Batched], np.ndarray]:
    def f(xs: Batched, ys: Batched) -> np.ndarray:
        per_task = []
        for x, y in zip(xs[:n_tasks], ys[:n_tasks]):
            d = x[:, :, None] - y[:, None, :]  # (B, n_x, n_y)
            wins = (d > 0).sum(axis=(1, 2)) + 0.5 * (d == 0).sum(axis=(1, 2))
            per_task.append(wins / (x.shape[1] * y.shape[1]))
        return np.mean(np.stack(per_task, axis=1), axis=1)

    return f


# ------------------------------------------------------------------- the bootstrap
def _resample(tasks: list[np.ndarray], reps: int, rng: np.random.Generator) -> Batched:
    """One stratified resample per row: each task's runs drawn with replacement."""
    return [t[rng.integers(0, t.size, size=(reps, t.size))] for t in tasks]


def stratified_bootstrap(
    statistic: Callable[..., np.ndarray],
    groups: Sequence[list[np.ndarray]],
    rng: np.random.Generator,
    reps: int = 2000,
    level: float = 0.95,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point, lo, hi) of a batched ``statistic(*groups)`` by stratified bootstrap.

    ``groups``: one list of per-task arrays per argument of ``statistic``; every group and
    every task within it is resampled independently. Percentile interval at ``level``.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError("rng must be a numpy.random.Generator (np.random.default_rng(seed))")
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    point = np.asarray(statistic(*[_as_batch(g) for g in groups]))[0]
    boot = np.asarray(statistic(*[_resample(g, reps, rng) for g in groups]))
    lo, hi = np.quantile(boot, [(1.0 - level) / 2.0, (1.0 + level) / 2.0], axis=0)
    return point, lo, hi


def _estimate(
    statistic: Callable[..., np.ndarray],
    groups: Sequence[list[np.ndarray]],
    rng: np.random.Generator | None,
    reps: int,
    level: float,
) -> Estimate:
    if rng is None:
        point = float(np.asarray(statistic(*[_as_batch(g) for g in groups]))[0])
        return Estimate(point, float("nan"), float("nan"), level)
    p, lo, hi = stratified_bootstrap(statistic, groups, rng, reps, level)
    return Estimate(float(p), float(lo), float(hi), level)


# ------------------------------------------------------------------ public estimators
def iqm(
    scores: Tasks | np.ndarray,
    rng: np.random.Generator | None = None,
    reps: int = 2000,
    level: float = 0.95,
) -> Estimate:
    """Interquartile mean of all runs pooled; CI by stratified bootstrap when ``rng`` is
    given (otherwise ``lo``/``hi`` are NaN)."""
    return _estimate(_iqm_b, [_tasks(scores)], rng, reps, level)


def aggregate_mean(
    scores: Tasks | np.ndarray,
    rng: np.random.Generator | None = None,
    reps: int = 2000,
    level: float = 0.95,
) -> Estimate:
    """Mean over tasks of each task's mean score, with its stratified-bootstrap CI."""
    return _estimate(_mean_b, [_tasks(scores)], rng, reps, level)


def performance_profile(
    scores: Tasks | np.ndarray,
    thresholds: Sequence[float] | np.ndarray,
    rng: np.random.Generator | None = None,
    reps: int = 2000,
    level: float = 0.95,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(profile, lo, hi): the fraction of runs scoring above each threshold, with
    pointwise stratified-bootstrap CIs (NaN without ``rng``)."""
    thr = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    f = _profile_b(thr)
    t = _tasks(scores)
    if rng is None:
        p = f(_as_batch(t))[0]
        nan = np.full_like(p, np.nan)
        return p, nan, nan.copy()
    p, lo, hi = stratified_bootstrap(f, [t], rng, reps, level)
    return p, lo, hi


def probability_of_improvement(
    x: Tasks | np.ndarray,
    y: Tasks | np.ndarray,
    rng: np.random.Generator | None = None,
    reps: int = 2000,
    level: float = 0.95,
) -> Estimate:
    """P(X > Y) averaged over tasks (task j of ``x`` against task j of ``y``); X and Y
    resampled independently, each stratified over tasks."""
    xs, ys = _tasks(x, "x"), _tasks(y, "y")
    if len(xs) != len(ys):
        raise ValueError(f"x has {len(xs)} tasks and y has {len(ys)}")
    return _estimate(_poi_b(len(xs)), [xs, ys], rng, reps, level)


def paired_difference(
    x: Sequence[float] | np.ndarray,
    y: Sequence[float] | np.ndarray,
    rng: np.random.Generator | None = None,
    reps: int = 2000,
    level: float = 0.95,
) -> Estimate:
    """Mean of ``x[i] - y[i]`` over matched pairs, with a bootstrap CI over the pairs."""
    xa = np.asarray(x, dtype=np.float64).reshape(-1)
    ya = np.asarray(y, dtype=np.float64).reshape(-1)
    if xa.shape != ya.shape:
        raise ValueError(f"paired samples differ in length: {xa.size} and {ya.size}")
    return _estimate(_mean_b, [_tasks([xa - ya], "differences")], rng, reps, level)
