"""ckil.bench.stats against rliable (point estimates exactly, CIs within Monte-Carlo
tolerance) and against brute-force references that need no library."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest

from ckil.bench import stats as st


def _data(seed: int, runs: int, tasks: int, ties: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(runs, tasks))
    if ties:  # the bimodal, tied scores of CartPole at tau = 1
        x = np.where(x > 0, 1.0, np.round(x, 1))
    return x


SHAPES = [(3, 3, False), (5, 2, True), (10, 3, False), (7, 1, True), (4, 4, True)]


# --------------------------------------------------------------------- rliable: points
@pytest.fixture(scope="module")
def rly():
    pytest.importorskip("rliable.library")
    from rliable import library, metrics

    return library, metrics


@pytest.mark.parametrize("runs,tasks,ties", SHAPES)
def test_point_estimates_equal_rliable(rly, runs, tasks, ties):
    library, metrics = rly
    x = _data(runs * 10 + tasks, runs, tasks, ties)
    y = _data(runs * 10 + tasks + 1, runs + 1, tasks, ties) + 0.2
    assert st.iqm(x).point == pytest.approx(metrics.aggregate_iqm(x), rel=1e-12, abs=1e-15)
    assert st.aggregate_mean(x).point == pytest.approx(
        metrics.aggregate_mean(x), rel=1e-12, abs=1e-15
    )
    assert st.probability_of_improvement(x, y).point == pytest.approx(
        metrics.probability_of_improvement(x, y), rel=1e-12, abs=1e-15
    )
    assert st.probability_of_improvement(x, x).point == 0.5
    thr = np.linspace(-2, 2, 17)
    ours, _, _ = st.performance_profile(x, thr)
    np.testing.assert_array_equal(ours, library.score_distributions(x, thr))


def _rly_ci(library, scores, func, reps):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # arch's random_state deprecation
        _, ci = library.get_interval_estimates(
            {"a": scores}, func, reps=reps, random_state=np.random.RandomState(0)
        )
    return np.asarray(ci["a"])


@pytest.mark.parametrize("which", ["iqm", "mean", "poi"])
def test_intervals_match_rliable_within_monte_carlo_error(rly, which):
    library, metrics = rly
    levels = np.array([0.0, 3.0, -2.0])  # tasks on different levels: stratification matters
    x = _data(1, 10, 3) + levels
    y = _data(2, 10, 3) + levels + 0.3
    reps = 500 if which == "poi" else 2000  # rliable's PoI bootstrap is slow (scipy per resample)
    rng = np.random.default_rng(0)
    if which == "iqm":
        ours = st.iqm(x, rng, reps)
        ref = _rly_ci(library, x, lambda s: np.array([metrics.aggregate_iqm(s)]), reps)
    elif which == "mean":
        ours = st.aggregate_mean(x, rng, reps)
        ref = _rly_ci(library, x, lambda s: np.array([metrics.aggregate_mean(s)]), reps)
    else:
        ours = st.probability_of_improvement(x, y, rng, reps)
        ref = _rly_ci(library, [x, y], metrics.probability_of_improvement, reps)
    width = float(ref[1].squeeze() - ref[0].squeeze())
    assert width > 0.05  # a real interval, so the tolerance below means something
    # the Monte-Carlo error of a 2.5% quantile at these resample counts is a few percent of
    # the interval's width
    tol = (0.15 if which == "poi" else 0.1) * width
    assert ours.lo == pytest.approx(float(ref[0].squeeze()), abs=tol)
    assert ours.hi == pytest.approx(float(ref[1].squeeze()), abs=tol)
    assert ours.lo < ours.point < ours.hi


def test_profile_intervals_match_rliable(rly):
    library, _ = rly
    x = _data(3, 10, 3)
    thr = np.array([-1.0, -0.3, 0.0, 0.4, 1.0])
    _, lo, hi = st.performance_profile(x, thr, np.random.default_rng(0), 2000)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, ci = library.create_performance_profile({"a": x}, thr, reps=2000)
    # a fraction of 30 runs moves in steps of 1/30: allow two steps
    np.testing.assert_allclose(lo, ci["a"][0], atol=2 / 30 + 1e-9)
    np.testing.assert_allclose(hi, ci["a"][1], atol=2 / 30 + 1e-9)


# --------------------------------------------------------- brute force, no library
def _iqm_brute(values: np.ndarray) -> float:
    v = sorted(values.ravel().tolist())
    k = len(v) // 4
    return float(np.mean(v[k : len(v) - k]))


def test_iqm_by_hand():
    assert st.iqm(np.array([1.0, 2.0, 3.0, 100.0])).point == 2.5  # drop 1 and 100
    assert st.iqm(np.array([[0.0, 5.0], [1.0, 9.0], [2.0, -7.0]])).point == pytest.approx(
        np.mean([0.0, 1.0, 2.0, 5.0])
    )
    x = _data(4, 9, 2)
    assert st.iqm(x).point == pytest.approx(_iqm_brute(x), rel=1e-12)


def test_probability_of_improvement_by_hand():
    x = [np.array([1.0, 2.0]), np.array([5.0])]
    y = [np.array([0.0, 1.0]), np.array([5.0, 6.0])]
    # task 0: 1>0, 1=1 (1/2), 2>0, 2>1 -> 3.5/4; task 1: 5=5 (1/2), 5<6 -> 0.5/2
    assert st.probability_of_improvement(x, y).point == pytest.approx((3.5 / 4 + 0.25) / 2)


def test_stratified_bootstrap_is_exact_on_a_tiny_problem():
    """The bootstrap distribution of the mean equals the exhaustive one: every
    stratified resample (each task's runs drawn from that task only) is equally likely."""
    tasks = [np.array([0.0, 1.0]), np.array([10.0, 20.0, 60.0])]
    exact = []
    for a in itertools.product(tasks[0], repeat=2):
        for b in itertools.product(tasks[1], repeat=3):
            exact.append((np.mean(a) + np.mean(b)) / 2)
    exact = np.array(exact)  # 4 * 27 = 108 equally likely resamples
    seen = []

    def stat(groups):
        (t0, t1) = groups
        assert t0.shape[1] == 2 and t1.shape[1] == 3
        assert set(np.unique(t0)) <= {0.0, 1.0} and set(np.unique(t1)) <= {10.0, 20.0, 60.0}
        seen.append((t0.mean(axis=1) + t1.mean(axis=1)) / 2)
        return seen[-1]

    point, lo, hi = st.stratified_bootstrap(stat, [tasks], np.random.default_rng(0), reps=40000)
    boot = seen[-1]
    assert point == pytest.approx((0.5 + 30.0) / 2)
    assert boot.mean() == pytest.approx(exact.mean(), abs=0.15)
    assert boot.std() == pytest.approx(exact.std(), rel=0.02)
    assert (lo, hi) == pytest.approx(tuple(np.quantile(exact, [0.025, 0.975])), abs=1.0)


def test_paired_difference_by_hand():
    e = st.paired_difference([3.0, 5.0, 10.0], [1.0, 5.0, 4.0])
    assert e.point == pytest.approx((2.0 + 0.0 + 6.0) / 3)
    e = st.paired_difference([3.0, 5.0, 10.0], [1.0, 5.0, 4.0], np.random.default_rng(0), 5000)
    assert 0.0 <= e.lo < e.point < e.hi <= 6.0
    with pytest.raises(ValueError, match="differ in length"):
        st.paired_difference([1.0, 2.0], [1.0])


def test_deterministic_given_the_seed_and_sensitive_to_it():
    x = _data(5, 6, 3)
    a = st.iqm(x, np.random.default_rng(7), 500)
    b = st.iqm(x, np.random.default_rng(7), 500)
    c = st.iqm(x, np.random.default_rng(8), 500)
    assert a == b
    assert (a.lo, a.hi) != (c.lo, c.hi)
    assert np.isnan(st.iqm(x).lo)  # no generator: no interval, never a made-up one


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="no runs"):
        st.iqm([np.array([1.0]), np.array([])])
    with pytest.raises(ValueError, match="non-finite"):
        st.aggregate_mean(np.array([[1.0, np.nan]]))
    with pytest.raises(ValueError, match="tasks"):
        st.probability_of_improvement(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(TypeError, match="Generator"):
        st.iqm(np.zeros(4), rng=np.random.RandomState(0))  # type: ignore[arg-type]
