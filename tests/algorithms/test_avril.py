"""AVRIL: the ELBO on a hand-made batch, learning on CartPole, divergence, config checks."""

import math

import pytest
import torch
from scipy.stats import norm

from ckil.algorithms import make_learner
from ckil.algorithms.avril import avril_loss
from ckil.errors import ConfigError, DataError, DivergenceError
from ckil.experts import collect

from .two_runs import first_batch_of_two_runs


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


def slow_avril_terms(q, qn, a, a2, mu, ls, gamma):
    n = len(a)
    nll = kl = td_nll = 0.0
    for i in range(n):
        logz = math.log(sum(math.exp(v) for v in q[i]))
        nll += -(q[i][a[i]] - logz) / n
        sd = math.exp(ls[i])
        kl += 0.5 * (-math.log(sd**2) - 1 + sd**2 + mu[i] ** 2) / n
        td_nll += -norm.logpdf(q[i][a[i]] - gamma * qn[i][a2[i]], mu[i], sd) / n
    return [nll + kl + td_nll, nll, kl, td_nll]


@pytest.mark.parametrize("state_only", [True, False])
def test_one_update_returns_the_elbo_of_its_batch_per_run(cartpole, state_only):
    """Two runs in one state: ``update`` returns each run's slow-formula terms on its batch,
    with the encoder's reward (mu, log sigma) read per state or per (state, action) and log
    sigma clamped to [log_sigma_min, log_sigma_max] (here tight enough to bind)."""
    cfg = {"batch_size": 8, "gamma": 0.8, "state_only": state_only}
    learner = make_learner("avril", **cfg, log_sigma_min=-0.02, log_sigma_max=0.03)
    _, state, stage, batch = first_batch_of_two_runs(learner, cartpole, 8)
    k = 2
    with torch.no_grad():
        q, qn = state.q(batch["s"]).tolist(), state.q(batch["s2"]).tolist()
        enc = state.encoder(batch["s"]).tolist()
    terms = stage.update(state, batch, 0)
    clamped = 0
    for r in range(2):
        a, a2 = batch["a"][r].tolist(), batch["a2"][r].tolist()
        if state_only:
            mu, ls = [e[0] for e in enc[r]], [e[1] for e in enc[r]]
        else:
            mu = [e[ai] for e, ai in zip(enc[r], a, strict=True)]
            ls = [e[k + ai] for e, ai in zip(enc[r], a, strict=True)]
        clamped += sum(not -0.02 <= x <= 0.03 for x in ls)
        ls = [min(max(x, -0.02), 0.03) for x in ls]
        got = [terms[key][r].item() for key in ("loss", "nll", "kl", "td_nll")]
        assert got == pytest.approx(slow_avril_terms(q[r], qn[r], a, a2, mu, ls, 0.8), rel=1e-5)
    assert clamped > 0  # the clamp was exercised
