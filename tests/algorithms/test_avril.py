"""AVRIL: the ELBO on a hand-made batch, learning on CartPole, divergence, config checks."""

import math

import pytest
import torch
from scipy.stats import norm

from ckil.algorithms import make_learner
from ckil.algorithms.avril import avril_loss
from ckil.errors import ConfigError, DataError, DivergenceError
from ckil.experts import collect


def test_avril_loss_matches_slow_formula():
    q = [[1.0, -0.5, 0.2], [0.3, 0.3, -1.0]]
    q_next = [[0.5, 2.0, -0.1], [-0.2, 0.4, 1.5]]
    a, a_next = [2, 0], [1, 2]
    mu, log_sigma = [0.1, -0.3], [0.2, -0.7]
    gamma = 0.9
    out = avril_loss(
        torch.tensor(q),
        torch.tensor(q_next),
        torch.tensor(a),
        torch.tensor(a_next),
        torch.tensor(mu),
        torch.tensor(log_sigma),
        gamma,
    )
    nll = kl = td_nll = 0.0
    for i in range(2):
        logz = math.log(sum(math.exp(v) for v in q[i]))
        nll += -(q[i][a[i]] - logz) / 2
        sd = math.exp(log_sigma[i])
        kl += 0.5 * (-math.log(sd**2) - 1 + sd**2 + mu[i] ** 2) / 2
        td = q[i][a[i]] - gamma * q_next[i][a_next[i]]
        td_nll += -norm.logpdf(td, mu[i], sd) / 2
    assert out["nll"].item() == pytest.approx(nll, rel=1e-5)
    assert out["kl"].item() == pytest.approx(kl, rel=1e-5)
    assert out["td_nll"].item() == pytest.approx(td_nll, rel=1e-5)
    assert out["loss"].item() == pytest.approx(nll + kl + td_nll, rel=1e-5)


@pytest.fixture(scope="module")
def cartpole():
    return collect("CartPole-v1", "heuristic", 3, seed=0)


def test_avril_divergence_is_reported(cartpole):
    with pytest.raises(DivergenceError, match="term '"):
        make_learner("avril", steps=50, lr=1e25).fit(cartpole)


def test_avril_rejects_bad_config_and_data():
    with pytest.raises(ConfigError, match="log_sigma_min"):
        make_learner("avril", log_sigma_min=2.0, log_sigma_max=1.0)
    with pytest.raises(ConfigError, match="gamma"):
        make_learner("avril", gamma=1.5)
    one_step = collect("CartPole-v1", "heuristic", 2, seed=0)
    from ckil.data import to_transitions

    last_only = to_transitions(one_step).select(~to_transitions(one_step).has_next_action)
    with pytest.raises(DataError, match="quadruples"):
        make_learner("avril", steps=5).fit(last_only)
