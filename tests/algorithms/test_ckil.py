"""CKIL learner: refusals, diagnostics, presets and learning."""

import logging

import numpy as np
import pytest

from ckil.algorithms import make_learner
from ckil.data import Dataset, Episode, to_transitions
from ckil.errors import CkilError, ConfigError, DataError
from ckil.evaluation import evaluate, random_return
from ckil.experts import collect


@pytest.fixture(scope="module")
def cartpole():
    return collect("CartPole-v1", "heuristic", 1, seed=0)


def test_refuses_data_without_quadruples():
    eps = tuple(Episode(np.zeros((2, 3)) + i, np.array([i % 2])) for i in range(4))
    with pytest.raises(DataError, match=r"no \(s, a, s', a'\) tuple"):
        make_learner("ckil", steps=5).fit(Dataset(eps, 2))


@pytest.mark.parametrize("h1", [0.0, -0.1, float("nan")])
def test_refuses_non_positive_bandwidth(h1):
    with pytest.raises(ConfigError, match="h1"):
        make_learner("ckil", h1=h1)


def test_paper_bandwidth_needs_a_paper_environment():
    ds = collect("MountainCar-v0", "heuristic", 1, seed=0)
    with pytest.raises(ConfigError, match="paper"):
        make_learner("ckil", bandwidth="paper", steps=5).fit(ds)


def test_zero_variance_dimension_is_handled(cartpole, caplog):
    eps = []
    for ep in cartpole.episodes:
        obs = np.concatenate([ep.observations, np.full((len(ep.observations), 1), 3.0)], axis=1)
        eps.append(Episode(obs, ep.actions, ep.rewards, ep.terminated, ep.truncated))
    ds = Dataset(tuple(eps), 2)
    with caplog.at_level(logging.WARNING, logger="ckil"):
        fit = make_learner("ckil", steps=20, h1=0.01).fit(ds)
    assert "zero variance" in caplog.text
    assert np.all(np.isfinite(fit.policy.action_probabilities(ds[0].observations)))


def test_non_finite_statistics_name_the_cause(cartpole):
    with pytest.raises(CkilError, match="not finite"):
        make_learner("ckil", h1=1e-300, backend="dense", steps=5, standardize=False).fit(cartpole)


def test_pi_star_range_is_logged_before_training(cartpole, caplog):
    with caplog.at_level(logging.INFO, logger="ckil"):
        fit = make_learner("ckil", steps=5, h1=0.01).fit(cartpole)
    ps = fit.log.info["pi_star"]
    assert 0.0 <= ps["min"] <= ps["median"] <= ps["max"] <= 1.0 + 1e-9
    assert "per-point optimum A/B" in caplog.text


def test_literal_reading_is_mis_scaled_below_one_half(cartpole):
    """The notes' diagnostic: with the action as a Gaussian coordinate and the constants kept,
    P-hat / T-hat at data points sits near (2 pi)^(-1/2) = 0.40, below 1/2."""
    fit = make_learner("ckil", preset="paper", mode="exact", steps=1).fit(cartpole)
    ps = fit.log.info["pi_star"]
    assert ps["median"] < 0.5
    assert fit.log.info["bandwidth"]["h1"] == 0.01  # Table 1, CartPole, tau = 1


def test_paper_preset_runs_minibatch(cartpole):
    fit = make_learner("ckil", preset="paper", steps=20).fit(cartpole)
    assert fit.log.info["mode"] == "minibatch"
    assert len(fit.log.records) >= 1


@pytest.mark.parametrize("mode", ["exact", "minibatch"])
def test_learns_cartpole_from_one_trajectory(cartpole, mode):
    fit = make_learner("ckil", mode=mode, steps=400, h1=0.001).fit(cartpole)
    got = evaluate(fit.policy, "CartPole-v1", 10)
    assert got.mean > random_return("CartPole-v1", 10).mean + 100


def test_subsampled_transitions_and_neighbors_backend(cartpole):
    data = to_transitions(cartpole, stride=5)
    dense = make_learner("ckil", steps=30, h1=0.01, backend="dense").fit(data)
    sparse = make_learner("ckil", steps=30, h1=0.01, backend="neighbors").fit(data)
    x = cartpole[0].observations
    np.testing.assert_allclose(
        dense.policy.action_probabilities(x), sparse.policy.action_probabilities(x), atol=1e-4
    )
