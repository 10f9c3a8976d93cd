"""Behavioural cloning specifics, and the training loop's divergence check."""

import numpy as np
import pytest

from ckil.algorithms import make_learner
from ckil.algorithms.base import obs_stats
from ckil.errors import ConfigError


def test_defaults_are_the_papers():
    c = make_learner("bc").config
    assert (c.hidden, c.activation, c.lr, c.batch_size, c.steps) == (
        (64, 64),
        "elu",
        1e-3,
        64,
        10_000,
    )
    assert make_learner("bc", preset="paper").config.normalize_obs is False


def test_bc_imitates_the_expert(cartpole_demos):
    from ckil.experts import get_expert

    res = make_learner("bc", steps=600).fit(cartpole_demos)
    loss = res.log.column("loss")
    assert res.log.column("step")[-1] == 599 and loss[-1] < 0.5 * loss[0]
    s, a = cartpole_demos.all_states_actions()
    assert np.mean(res.policy.predict(s) == a) > 0.9
    rng = np.random.default_rng(0)
    probe = s[rng.integers(len(s), size=200)] + rng.normal(scale=0.02, size=(200, 4))
    agree = np.mean(
        res.policy.predict(probe) == get_expert("heuristic", "CartPole-v1").predict(probe)
    )
    assert agree > 0.85
    np.testing.assert_allclose(res.policy.obs_mean.numpy(), s.mean(0), rtol=1e-5, atol=1e-6)


def test_bc_without_normalisation(cartpole_demos):
    pol = make_learner("bc", steps=5, normalize_obs=False).fit(cartpole_demos).policy
    np.testing.assert_array_equal(pol.obs_mean.numpy(), 0.0)
    np.testing.assert_array_equal(pol.obs_std.numpy(), 1.0)


def test_bc_bad_values():
    with pytest.raises(ConfigError, match="option 'lr' must be > 0"):
        make_learner("bc", lr=0.0)
    with pytest.raises(ConfigError, match="option 'activation' must be one of elu, relu, tanh"):
        make_learner("bc", activation="gelu")
    with pytest.raises(ConfigError, match="option 'hidden' must be a list of positive integers"):
        make_learner("bc", hidden=(64, 0))
    with pytest.raises(ConfigError, match="option 'normalize_obs' must be true or false"):
        make_learner("bc", normalize_obs="yes")


def test_helpers():
    mean, std = obs_stats(np.array([[1.0, 5.0], [3.0, 5.0]]))
    np.testing.assert_array_equal(mean, [2.0, 5.0])
    np.testing.assert_array_equal(std, [1.0, 1.0])  # the constant column gets std 1
