"""Heuristic experts, collection determinism and epsilon perturbation."""

import numpy as np
import pytest

from ckil.envs import ENV_IDS, make_env
from ckil.errors import CkilError
from ckil.evaluation import evaluate
from ckil.experts import HEURISTICS, collect, get_expert


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_heuristic_returns_valid_actions(env_id):
    expert = get_expert("heuristic", env_id)
    env = make_env(env_id)
    try:
        obs = np.stack([env.observation_space.sample() for _ in range(64)]).astype(np.float64)
        n = env.action_space.n
    finally:
        env.close()
    a = expert.predict(obs)
    assert a.shape == (64,) and a.dtype == np.int64 and ((a >= 0) & (a < n)).all()
    p = expert.action_probabilities(obs)
    assert p.shape == (64, n)
    np.testing.assert_allclose(p.sum(1), 1.0)
    np.testing.assert_array_equal(p.argmax(1), a)
    single = expert.predict(obs[0])
    assert single.shape == () and int(single) == a[0]


def test_unknown_expert():
    with pytest.raises(CkilError, match="unknown expert 'oracle'"):
        get_expert("oracle", "CartPole-v1")
    with pytest.raises(CkilError, match="no built-in heuristic expert for FrozenLake-v1"):
        get_expert("heuristic", "FrozenLake-v1")
    with pytest.raises(FileNotFoundError, match="policy file not found"):
        get_expert("policy:/no/such/file.safetensors", "CartPole-v1")


def _same(a, b):
    assert len(a) == len(b)
    for ea, eb in zip(a, b):
        np.testing.assert_array_equal(ea.observations, eb.observations)
        np.testing.assert_array_equal(ea.actions, eb.actions)
        np.testing.assert_array_equal(ea.rewards, eb.rewards)
        assert (ea.terminated, ea.truncated) == (eb.terminated, eb.truncated)


def test_collect_is_deterministic_and_independent_of_n_envs():
    a = collect("Acrobot-v1", "heuristic", 4, seed=3, n_envs=4)
    b = collect("Acrobot-v1", "heuristic", 4, seed=3, n_envs=4)
    c = collect("Acrobot-v1", "heuristic", 4, seed=3, n_envs=1)
    _same(a, b)
    _same(a, c)
    d = collect("Acrobot-v1", "heuristic", 4, seed=4)
    assert not np.array_equal(a[0].observations[0], d[0].observations[0])
    assert a.env_id == "Acrobot-v1" and a.n_actions == 3 and a.obs_dim == 6
    assert a.metadata == {"expert": "heuristic", "seed": 3, "epsilon": 0.0, "deterministic": True}


def test_collected_episodes_are_consistent():
    ds = collect("CartPole-v1", "heuristic", 2, seed=0)
    for ep in ds:
        # CartPole gives reward 1 per step; a 500-step episode is a time-limit end.
        np.testing.assert_array_equal(ep.rewards, np.ones(len(ep)))
        assert ep.truncated == (len(ep) == 500) and ep.terminated == (len(ep) < 500)
    # episode i resets with seed + i
    env = make_env("CartPole-v1")
    try:
        obs, _ = env.reset(seed=1)
    finally:
        env.close()
    np.testing.assert_array_equal(ds[1].observations[0], obs)


def test_epsilon_perturbation_rate_and_determinism():
    eps = 0.2
    a = collect("CartPole-v1", "heuristic", 3, seed=0, epsilon=eps, n_envs=3)
    b = collect("CartPole-v1", "heuristic", 3, seed=0, epsilon=eps, n_envs=1)
    _same(a, b)
    expert = get_expert("heuristic", "CartPole-v1")
    s, act = a.all_states_actions()
    changed = float(np.mean(expert.predict(s) != act))
    # A random replacement equals the expert's action half the time (2 actions): rate eps / 2.
    assert changed == pytest.approx(eps / 2, abs=0.04)
    clean = collect("CartPole-v1", "heuristic", 1, seed=0)
    s0, a0 = clean.all_states_actions()
    np.testing.assert_array_equal(expert.predict(s0), a0)
    with pytest.raises(CkilError, match=r"epsilon must be in \[0, 1\], got 1.5"):
        collect("CartPole-v1", "heuristic", 1, epsilon=1.5)


@pytest.mark.parametrize(
    "env_id,floor",
    [
        ("CartPole-v1", 475.0),
        ("Acrobot-v1", -150.0),
        ("MountainCar-v0", -160.0),
        ("LunarLander-v3", 150.0),
    ],
)
def test_expert_return_floor(env_id, floor):
    r = evaluate(get_expert("heuristic", env_id), env_id, 4, seed=10_000)
    assert r.mean >= floor


def test_heuristics_cover_the_paper_envs():
    assert set(HEURISTICS) == set(ENV_IDS)
