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
    fit = make_learner("ckil_tabular", grid="mountaincar", lam=0.0, steps=3000).fit(pool)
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


@pytest.mark.parametrize("weighting", ["sum", "mean", "normalized"])
def test_one_step_from_uniform_matches_the_closed_form(weighting):
    """At uniform pi (zero logits) the entropy's gradient through the softmax vanishes and the
    balance term's is -(2 w / C)(A_{s'a'} - mean_a A_{s'a}), with w = 1 (sum),
    1 / (n_cells C n_tuples) (mean) or 1 / B_{s'} (normalized). One SGD step of size lr moves
    the logits by lr times minus that; cells that are never a next state stay uniform."""
    from ckil.data import to_transitions
    from ckil.envs import mountaincar_grid

    pool = collect("MountainCar-v0", "heuristic", 1, seed=0, epsilon=0.05)
    lr = 1e4 if weighting == "mean" else 0.5  # mean's w is ~1e-5: a visible step needs a big lr
    fit = make_learner(
        "ckil_tabular", grid="mountaincar", loss_weighting=weighting, steps=1, lr=lr
    ).fit(pool)
    q = to_transitions(pool).quadruples()
    g = mountaincar_grid(15)
    est = CountingEstimator(g.n_states, 3).fit(
        g.index(q.states), q.actions, g.index(q.next_states), q.next_actions
    )
    A, B = est.balance_statistics()
    visited = np.flatnonzero(est.eta_sas_.sum(axis=(0, 1)) > 0)
    w = {
        "sum": np.ones(visited.size),
        "mean": np.full(visited.size, 1.0 / (visited.size * 3 * len(q))),
        "normalized": 1.0 / B[visited],
    }[weighting]
    Av = A[visited]
    logits = lr * (2 * w[:, None] / 3) * (Av - Av.mean(1, keepdims=True))
    want = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    np.testing.assert_allclose(fit.policy.table[visited], want, rtol=1e-9, atol=1e-12)
    others = np.setdiff1d(np.arange(g.n_states), visited)
    np.testing.assert_allclose(fit.policy.table[others], 1 / 3)
    assert np.abs(want - 1 / 3).max() > 1e-3  # the step really moved the table


def test_kl_to_expert_falls_with_more_trajectories():
    pool = collect("MountainCar-v0", "heuristic", 15, seed=0, epsilon=0.05)
    ref = collect("MountainCar-v0", "heuristic", 5, seed=999, epsilon=0.05)
    states = np.concatenate([ep.observations for ep in ref])
    expert = EpsilonPerturbed(get_expert("heuristic", "MountainCar-v0"), 0.05)
    kl = {
        tau: empirical_kl(
            expert,
            make_learner("ckil_tabular", grid="mountaincar").fit(pool.subset(range(tau))).policy,
            states,
        )
        for tau in (1, 15)
    }
    # Better than a uniform policy already from one trajectory, and better still from 15.
    assert kl[15] < kl[1] < empirical_kl(expert, RandomPolicy(3), states)


def test_bc_tabular_one_step_by_hand():
    """From zero logits the summed cross-entropy is N ln A, and one SGD step moves logit
    (cell, a) by lr (count(cell, a) - count(cell) / A)."""
    from ckil.algorithms.engine import Runs
    from ckil.data import to_transitions

    data = to_transitions(collect("MountainCar-v0", "heuristic", 1, seed=0, epsilon=0.05))
    learner = make_learner("bc_tabular", grid="mountaincar", lr=0.3)
    state = learner.init_state([data], learner.config, Runs((0,)))
    stage = next(iter(learner.stages(state, learner.config)))
    terms = stage.update(state, None, 0)
    n, k = len(data), 3
    assert set(terms) == {"loss"}
    assert terms["loss"].shape == (1,)
    assert terms["loss"].item() == pytest.approx(n * np.log(k), rel=1e-12)
    counts = np.zeros((state.grid.n_states, k))
    np.add.at(counts, (state.grid.index(data.states), data.actions), 1.0)
    want = 0.3 * (counts - counts.sum(1, keepdims=True) / k)
    np.testing.assert_allclose(state.logits.detach().numpy(), want, rtol=1e-12, atol=1e-15)


def test_ckil_tabular_update_terms_by_hand():
    """From uniform pi (zero logits) one update returns its terms under their log names:
    the entropy term lam * n_cells * ln(1/A) over the cells it weighs, and loss = balance +
    entropy term."""
    from ckil.algorithms.engine import Runs
    from ckil.data import to_transitions

    data = to_transitions(collect("MountainCar-v0", "heuristic", 1, seed=0, epsilon=0.05))
    learner = make_learner("ckil_tabular", grid="mountaincar", lam=0.3)
    state = learner.init_state([data], learner.config, Runs((0,)))
    stage = next(iter(learner.stages(state, learner.config)))
    terms = stage.update(state, None, 0)
    assert set(terms) == {"loss", "balance", "entropy_term"}
    n_cells = len(state.vis)
    assert terms["entropy_term"].item() == pytest.approx(0.3 * n_cells * np.log(1 / 3), rel=1e-9)
    total = terms["balance"].item() + terms["entropy_term"].item()
    assert terms["loss"].item() == pytest.approx(total, rel=1e-12)
