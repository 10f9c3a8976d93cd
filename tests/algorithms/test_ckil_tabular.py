"""Tabular CKIL: counting estimators (equation (15)) and the balance optimum."""

import numpy as np
import pytest

from ckil.algorithms import make_learner
from ckil.algorithms.ckil_tabular import CountingEstimator
from ckil.evaluation import empirical_kl
from ckil.experts import collect, get_expert
from ckil.policies import EpsilonPerturbed, RandomPolicy


def test_counting_estimator_matches_hand_counts():
    s = np.array([0, 0, 0, 1])
    a = np.array([1, 1, 0, 1])
    s2 = np.array([1, 2, 1, 0])
    a2 = np.array([0, 0, 1, 1])
    est = CountingEstimator(3, 2).fit(s, a, s2, a2)
    T, P = est.transition(), est.joint()
    assert T[0, 1, 1] == pytest.approx(0.5) and T[0, 1, 2] == pytest.approx(0.5)
    assert P[0, 1, 1, 0] == pytest.approx(0.5) and P[0, 1, 1, 1] == 0.0
    assert T[1, 1, 0] == 1.0
    # eta(s, a) = 0: uniform.
    np.testing.assert_allclose(T[2, 0], 1 / 3)
    np.testing.assert_allclose(P[2, 1], 1 / 6)
    np.testing.assert_allclose(P.sum(axis=(2, 3)), 1.0)
    A, B = est.balance_statistics()
    # By hand, next cell 1: (0,1) contributes eta=2 * P(1,0|0,1)=.5 * T(1|0,1)=.5; (0,0) gives 1*1*1 at a'=1.
    assert A[1, 0] == pytest.approx(2 * 0.5 * 0.5)
    assert A[1, 1] == pytest.approx(1.0)
    assert B[1] == pytest.approx(2 * 0.25 + 1.0)


def test_policy_reaches_balance_optimum_without_entropy():
    pool = collect("MountainCar-v0", "heuristic", 3, seed=0, epsilon=0.05)
    fit = make_learner("ckil_tabular", lam=0.0, steps=3000).fit(pool)
    from ckil.data import to_transitions
    from ckil.envs import mountaincar_grid

    q = to_transitions(pool).quadruples()
    g = mountaincar_grid(15)
    est = CountingEstimator(g.n_states, 3).fit(
        g.index(q.states), q.actions, g.index(q.next_states), q.next_actions
    )
    A, B = est.balance_statistics()
    visited = np.flatnonzero(B > 0)
    star = A[visited] / B[visited, None]
    np.testing.assert_allclose(fit.policy.table[visited], star, atol=0.02)


def test_kl_to_expert_falls_with_more_trajectories():
    pool = collect("MountainCar-v0", "heuristic", 15, seed=0, epsilon=0.05)
    ref = collect("MountainCar-v0", "heuristic", 5, seed=999, epsilon=0.05)
    states = np.concatenate([ep.observations for ep in ref])
    expert = EpsilonPerturbed(get_expert("heuristic", "MountainCar-v0"), 0.05)
    kl = {
        tau: empirical_kl(
            expert, make_learner("ckil_tabular").fit(pool.subset(range(tau))).policy, states
        )
        for tau in (1, 15)
    }
    assert kl[15] < kl[1] < empirical_kl(expert, RandomPolicy(3), states) + 0.5
