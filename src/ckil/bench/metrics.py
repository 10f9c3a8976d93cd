"""Registered run metrics: what a sweep records about each trained policy besides its return.

A metric is a function ``metric(ctx: RunContext) -> float`` registered under a name with
:func:`register_metric`. A sweep config names the metrics an experiment records
(``metrics = ["kl"]``); every run of that experiment then stores ``metrics[name]`` in its
results row. ``"return"`` (the mean evaluation return) is always recorded, as the row's
``eval`` block, and is registered too so that a report can ask for any metric by name.

Metrics never look at environment ids: what a metric needs (the expert, its epsilon, the
training data) comes in the :class:`RunContext`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ckil.data import Dataset, Transitions
from ckil.errors import CkilError
from ckil.evaluation import EvalResult
from ckil.policies import Policy
from ckil.registries import registrar

__all__ = ["METRICS", "Metric", "RunContext", "compute_metrics", "register_metric"]


@dataclass(frozen=True)
class RunContext:
    """Everything a metric may use about one finished run."""

    env_id: str
    variant: str
    policy: Policy
    train: Transitions  # the transitions the learner was trained on
    pool: Dataset  # the expert pool the training episodes were drawn from
    episodes: tuple[int, ...]  # the pool indices of the training episodes
    data_seed: int  # the run's data seed
    expert: str  # the pool's expert name (heuristic, zoo, sb3:PATH, policy:PATH)
    epsilon: float  # the pool's action perturbation
    evaluation: EvalResult

    def held_out_states(self, n_episodes: int = 100) -> np.ndarray:
        """States of up to ``n_episodes`` pool episodes the run did not train on
        (:func:`ckil.evaluation.held_out_states`, drawn with the run's data seed)."""
        from ckil.evaluation import held_out_states

        return held_out_states(self.pool, self.episodes, n_episodes=n_episodes, seed=self.data_seed)


Metric = Callable[[RunContext], float]
METRICS: dict[str, Metric] = {}


register_metric = registrar(METRICS, "metric")
"""Decorator: ``@register_metric("name")`` registers a metric (names are unique)."""


def check_metrics(names: tuple[str, ...]) -> None:
    unknown = [n for n in names if n not in METRICS]
    if unknown:
        raise CkilError(f"unknown metric {unknown[0]!r}; registered: {', '.join(sorted(METRICS))}")


def compute_metrics(names: tuple[str, ...], ctx: RunContext) -> dict[str, float]:
    """``{name: metric(ctx)}`` for the named metrics (``"return"`` is skipped: the row's
    ``eval`` block holds it)."""
    check_metrics(names)
    return {n: float(METRICS[n](ctx)) for n in names if n != "return"}


@register_metric("return")
def mean_return(ctx: RunContext) -> float:
    """Mean undiscounted return over the run's evaluation episodes."""
    return ctx.evaluation.mean


@register_metric("kl")
def kl_to_expert(ctx: RunContext) -> float:
    """KL(expert || learner) in nats by :func:`ckil.evaluation.empirical_kl` (the one KL, with
    its documented floor), over the states of up to 100 pool episodes the run did not train
    on, so it is out of sample; the expert is the pool's, with the pool's epsilon mixed into
    its action probabilities (exactly how the data were generated). Computed for any policy,
    tabular or not."""
    from ckil.evaluation import empirical_kl
    from ckil.experts import get_expert
    from ckil.policies import EpsilonPerturbed

    expert = EpsilonPerturbed(get_expert(ctx.expert, ctx.env_id), ctx.epsilon)
    return empirical_kl(expert, ctx.policy, ctx.held_out_states())
