"""Learners behind one interface; see :mod:`ckil.algorithms.base`."""

from ckil.algorithms.base import (
    FitResult,
    Learner,
    TrainingLog,
    available_algorithms,
    get_learner_class,
    make_learner,
)

__all__ = [
    "FitResult",
    "Learner",
    "TrainingLog",
    "available_algorithms",
    "get_learner_class",
    "make_learner",
]
