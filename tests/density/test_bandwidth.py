"""Bandwidth rules pinned to values computed by hand, and likelihood cross-validation
against a bandwidth known from theory."""

import math

import numpy as np
import pytest

from ckil.density import PAPER_H1, paper_h1, rule_of_thumb, select_bandwidth_cv
from ckil.density.bandwidth import CV_FACTORS
from ckil.errors import ConfigError


@pytest.mark.parametrize(
    ("env", "tau", "want"),
    [
        # Table 1 of the paper, row by row, and taus between rows (nearest row at or below).
        ("CartPole-v1", 1, 0.01),
        ("CartPole-v1", 3, 0.005),
        ("CartPole-v1", 5, 0.005),
        ("CartPole-v1", 7, 0.001),
        ("CartPole-v1", 10, 0.0008),
        ("CartPole-v1", 15, 0.0001),
        ("CartPole-v1", 1000, 0.0001),
        ("CartPole-v1", 0, 0.01),  # tau below the table: its first row
        ("Acrobot-v1", 1, 0.1),
        ("Acrobot-v1", 2, 0.1),
        ("Acrobot-v1", 3, 0.05),
        ("Acrobot-v1", 9, 0.01),
        ("Acrobot-v1", 10, 0.008),
        ("Acrobot-v1", 15, 0.005),
        ("LunarLander-v3", 1, 0.009),
        ("LunarLander-v3", 3, 0.005),
        ("LunarLander-v3", 7, 0.0005),
        ("LunarLander-v3", 14, 0.00008),
        ("LunarLander-v3", 15, 0.00005),
    ],
)
def test_paper_h1_is_table_1(env, tau, want):
    assert paper_h1(env, tau) == want


def test_paper_table_has_exactly_the_papers_rows():
    assert set(PAPER_H1) == {"Acrobot-v1", "CartPole-v1", "LunarLander-v3"}
    assert all(sorted(t) == [1, 3, 7, 10, 15] for t in PAPER_H1.values())


@pytest.mark.parametrize("env", ["MountainCar-v0", None, "LunarLander-v2"])
def test_paper_h1_refuses_other_environments(env):
    with pytest.raises(ConfigError, match="bandwidth 'paper' is defined only for"):
        paper_h1(env, 3)


@pytest.mark.parametrize(
    ("n", "m", "rule", "want"),
    [
        # Scott: sigma = n^(-1/(m+4)), h = sigma^2.
        (100, 4, "scott", 10**-0.5),  # 100^(-2/8)
        (10_000, 4, "scott", 0.1),  # 10^4^(-2/8)
        (32, 1, "scott", 0.25),  # 32^(-2/5) = 2^-2
        (1, 3, "scott", 1.0),
        (2**16, 4, "scott", 2**-4),  # 2^16^(-2/8)
        # Silverman: sigma = (4/(m+2))^(1/(m+4)) n^(-1/(m+4)).
        (1000, 2, "silverman", 0.1),  # (4/4)^(1/6) = 1, 1000^(-2/6)
        (1024, 6, "silverman", 2**-2.2),  # (1/2)^(1/10) * 2^(-10/10), squared
        (32, 1, "silverman", (4 / 3) ** 0.4 * 0.25),
    ],
)
def test_rules_of_thumb_by_hand(n, m, rule, want):
    assert rule_of_thumb(n, m, rule) == pytest.approx(want, rel=1e-12)


def test_rule_of_thumb_default_is_scott_and_bad_input_is_refused():
    assert rule_of_thumb(100, 4) == rule_of_thumb(100, 4, "scott")
    with pytest.raises(ConfigError, match="n >= 1 and m >= 1"):
        rule_of_thumb(0, 4)
    with pytest.raises(ConfigError, match="n >= 1 and m >= 1"):
        rule_of_thumb(10, 0)
    with pytest.raises(ConfigError, match="unknown rule of thumb 'scot'"):
        rule_of_thumb(10, 2, "scot")


def _clusters(n, sigma, seed, n_clusters=3):
    """(s, a) takes n_clusters values far apart, so T-hat(. | s, a) is a plain 1-D Gaussian KDE
    of that cluster's s' = s + N(0, sigma^2)."""
    rng = np.random.default_rng(seed)
    centers = 60.0 * np.arange(n_clusters, dtype=float)
    s = centers[rng.integers(n_clusters, size=n)][:, None]
    s2 = s + sigma * rng.normal(size=(n, 1))
    zeros = np.zeros(n, int)
    return s, zeros, s2, zeros


@pytest.mark.parametrize("sigma", [0.05, 0.5])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cv_recovers_the_optimal_bandwidth_of_gaussian_data(sigma, seed):
    """For Gaussian data the best kernel variance for n points is close to
    sigma^2 (4 / (3 n))^(2/5) (Silverman's, optimal in MISE). Likelihood CV on a grid of
    factors of 2 lands within a factor 4 of it, for noise levels 10x apart and several seeds;
    the grid spans a factor 2^11, so a CV that picks an end, or the wrong extremum, misses."""
    n = 2400
    s, a, s2, a2 = _clusters(n, sigma, seed)
    h, details = select_bandwidth_cv(s, a, s2, a2, n_actions=1, seed=seed)
    per_cluster = details["n_train"] / 3
    target = sigma**2 * (4 / (3 * per_cluster)) ** 0.4
    assert target / 4 <= h <= 4 * target, (h, target)
    assert details["n_train"] == n - round(0.2 * n) and details["n_test"] == round(0.2 * n)
    assert details["rescale"] == 1.0
    scores = details["mean_loglik"]
    assert all(math.isfinite(v) for v in scores)
    assert h == details["grid"][int(np.argmax(scores))]
    # The likelihood rises to the optimum and falls after it (a single peak on this grid).
    k = int(np.argmax(scores))
    assert np.all(np.diff(scores[: k + 1]) > 0) and np.all(np.diff(scores[k:]) < 0)


def test_cv_grid_and_rescale_to_the_full_size():
    n = 1000
    s, a, s2, a2 = _clusters(n, 0.3, 0)
    h, d = select_bandwidth_cv(s, a, s2, a2, n_actions=1, max_train=500)
    # 200 held out, 800 train, searched on 500 of them, carried to 800 at Scott's rate.
    assert d["n_train"] == 500 and d["n_test"] == 200
    base = 500 ** (-2 / 5)
    np.testing.assert_allclose(d["grid"], [base * 2.0**e for e in range(-10, 2)], rtol=1e-12)
    assert d["rescale"] == pytest.approx((800 / 500) ** (-2 / 5), rel=1e-12)
    assert h == pytest.approx(d["grid"][int(np.argmax(d["mean_loglik"]))] * d["rescale"])
    assert CV_FACTORS == tuple(2.0**e for e in range(-10, 2))


def test_cv_holdout_and_max_test():
    s, a, s2, a2 = _clusters(500, 0.3, 0)
    _, d = select_bandwidth_cv(s, a, s2, a2, n_actions=1, holdout=0.5, max_test=100)
    assert d["n_test"] == 100 and d["n_train"] == 400
    _, d = select_bandwidth_cv(s, a, s2, a2, n_actions=1, holdout=0.1)
    assert d["n_test"] == 50 and d["n_train"] == 450


def test_cv_skips_held_out_actions_never_seen_in_training():
    """With the indicator kernel T-hat is undefined for an action absent from the training
    part; such held-out tuples are skipped, not scored -inf, not an error."""
    n = 200
    s, a, s2, a2 = _clusters(n, 0.3, 0)
    a = a.copy()
    a[0] = 1  # action 1 occurs once only
    skipped = 0
    for seed in range(12):
        _, d = select_bandwidth_cv(s, a, s2, a2, n_actions=2, seed=seed)
        assert all(math.isfinite(v) for v in d["mean_loglik"])
        skipped += d["n_test"] < 40
    assert skipped > 0  # at some seed the action-1 tuple was held out


def test_cv_needs_ten_tuples():
    s, a, s2, a2 = _clusters(9, 0.3, 0)
    with pytest.raises(ConfigError, match="at least 10 tuples, got 9"):
        select_bandwidth_cv(s, a, s2, a2, n_actions=1)


def test_messages_name_the_choices():
    with pytest.raises(ConfigError) as err:
        paper_h1("MountainCar-v0", 3)
    assert str(err.value) == (
        "bandwidth 'paper' is defined only for Acrobot-v1, CartPole-v1, LunarLander-v3 (data "
        "from 'MountainCar-v0'); choose another bandwidth rule or set h1"
    )


def test_cv_documented_defaults_and_determinism():
    import inspect

    p = inspect.signature(select_bandwidth_cv).parameters
    assert (p["holdout"].default, p["max_test"].default, p["max_train"].default) == (
        0.2,
        2000,
        5000,
    )
    assert p["seed"].default == 0 and p["action_kernel"].default == "indicator"
    s, a, s2, a2 = _clusters(300, 0.3, 0)
    h0, d0 = select_bandwidth_cv(s, a, s2, a2, n_actions=1)
    h1, d1 = select_bandwidth_cv(s, a, s2, a2, n_actions=1, seed=0)
    assert h0 == h1 and d0 == d1  # the default seed is 0, and the split is reproducible
    _, d2 = select_bandwidth_cv(s, a, s2, a2, n_actions=1, seed=1)
    assert d2["mean_loglik"] != d0["mean_loglik"]  # another seed, another split


def test_cv_default_caps_on_held_out_and_search_sizes():
    """At most 2000 held-out tuples and a search on at most 5000 training tuples (1-D, cheap)."""
    n = 10_010
    s, a, s2, a2 = _clusters(n, 0.3, 0)
    _, d = select_bandwidth_cv(s, a, s2, a2, n_actions=1, factors=(1.0,))  # one grid point
    assert (d["n_test"], d["n_train"]) == (2000, 5000)
    assert d["rescale"] == pytest.approx(((n - 2000) / 5000) ** (-2 / 5), rel=1e-12)


def test_cv_smallest_sizes():
    s, a, s2, a2 = _clusters(10, 0.3, 0)
    _, d = select_bandwidth_cv(s, a, s2, a2, n_actions=1, holdout=0.1)
    assert (d["n_test"], d["n_train"]) == (2, 8)  # at least two held out


def test_cv_without_constants_shifts_each_score_by_the_dropped_log_constant():
    """normalize=False drops K3's (2 pi h)^(-m/2) (K2's cancels in W), so each held-out mean
    log T-hat rises by exactly m/2 log(2 pi h) at that grid point h."""
    s, a, s2, a2 = _clusters(200, 0.3, 0)
    s, s2 = np.hstack([s, s]), np.hstack([s2, s2 + 0.1])  # m = 2
    _, with_c = select_bandwidth_cv(s, a, s2, a2, n_actions=1)
    _, without = select_bandwidth_cv(s, a, s2, a2, n_actions=1, normalize=False)
    want = np.array(with_c["mean_loglik"]) + np.log(2 * np.pi * np.array(with_c["grid"]))
    np.testing.assert_allclose(without["mean_loglik"], want, rtol=1e-9)


def test_cv_with_smooth_action_kernels_scores_every_held_out_tuple():
    """Only the indicator kernel makes T-hat undefined for an action absent from training;
    with Aitchison-Aitken every held-out tuple is scored, and the kernel and the number of
    actions it spreads over change the scores."""
    n = 200
    s, a, s2, a2 = _clusters(n, 0.3, 0)
    a = a.copy()
    a[0] = 1
    scores = {}
    for seed in range(6):
        _, ind = select_bandwidth_cv(s, a, s2, a2, n_actions=2, seed=seed)
        _, aa = select_bandwidth_cv(
            s, a, s2, a2, n_actions=2, seed=seed, action_kernel="aitchison_aitken"
        )
        assert aa["n_test"] == round(0.2 * n) and all(math.isfinite(v) for v in aa["mean_loglik"])
        scores[seed] = (ind, aa)
    assert any(i["n_test"] < a_["n_test"] for i, a_ in scores.values())
    # Actions at random, s' shifted by the action: the action factor's weights matter.
    a = np.random.default_rng(1).integers(2, size=n)
    s2 = s2 + 0.3 * a[:, None]
    _, aa2 = select_bandwidth_cv(s, a, s2, a2, n_actions=2, action_kernel="aitchison_aitken")
    _, aa3 = select_bandwidth_cv(s, a, s2, a2, n_actions=3, action_kernel="aitchison_aitken")
    assert aa2["mean_loglik"] != aa3["mean_loglik"]  # lambda / (c - 1) depends on c
    _, g = select_bandwidth_cv(s, a, s2, a2, n_actions=2, action_kernel="gaussian")
    assert g["mean_loglik"] != aa2["mean_loglik"] and all(
        math.isfinite(v) for v in g["mean_loglik"]
    )
