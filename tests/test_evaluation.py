"""Vectorised evaluation: agrees with the sequential loop, independent of n_envs, seeded."""

import numpy as np
import pytest

from ckil.errors import CkilError
from ckil.evaluation import EvalResult, evaluate, evaluate_sequential, random_return, rollout
from ckil.experts import get_expert
from ckil.policies import MLPPolicy, RandomPolicy


@pytest.fixture(scope="module")
def mlp_lunar():
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return MLPPolicy(8, 4)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1", "LunarLander-v3"])
def test_evaluate_equals_sequential_for_a_deterministic_policy(env_id):
    pol = get_expert("heuristic", env_id)
    n = 5 if env_id == "LunarLander-v3" else 6
    vec = evaluate(pol, env_id, n, seed=123, n_envs=4)
    seq = evaluate_sequential(pol, env_id, n, seed=123)
    np.testing.assert_array_equal(vec.returns, seq.returns)
    np.testing.assert_array_equal(vec.lengths, seq.lengths)


def test_evaluate_equals_sequential_for_an_mlp(mlp_lunar):
    vec = evaluate(mlp_lunar, "LunarLander-v3", 6, seed=0, n_envs=4)
    seq = evaluate_sequential(mlp_lunar, "LunarLander-v3", 6, seed=0)
    np.testing.assert_array_equal(vec.lengths, seq.lengths)
    np.testing.assert_allclose(vec.returns, seq.returns, rtol=0, atol=1e-9)


def test_start_shift_variant_evaluates(mlp_lunar):
    vec = evaluate(mlp_lunar, "LunarLander-v3", 3, seed=0, n_envs=2, variant="start_shift")
    seq = evaluate_sequential(mlp_lunar, "LunarLander-v3", 3, seed=0, variant="start_shift")
    np.testing.assert_array_equal(vec.lengths, seq.lengths)
    normal = evaluate(mlp_lunar, "LunarLander-v3", 3, seed=0, n_envs=2)
    assert vec.variant == "start_shift" and not np.array_equal(vec.returns, normal.returns)


@pytest.mark.parametrize("n_envs", [1, 3, 7, 50])
def test_results_independent_of_n_envs(n_envs):
    pol = get_expert("heuristic", "Acrobot-v1")
    ref = evaluate(pol, "Acrobot-v1", 7, seed=5, n_envs=2)
    r = evaluate(pol, "Acrobot-v1", 7, seed=5, n_envs=n_envs)
    np.testing.assert_array_equal(r.returns, ref.returns)
    np.testing.assert_array_equal(r.lengths, ref.lengths)


def test_stochastic_evaluation_is_reproducible_and_independent_of_n_envs(mlp_lunar):
    a = evaluate(mlp_lunar, "LunarLander-v3", 5, seed=1, n_envs=5, deterministic=False)
    b = evaluate(mlp_lunar, "LunarLander-v3", 5, seed=1, n_envs=2, deterministic=False)
    np.testing.assert_array_equal(a.returns, b.returns)
    det = evaluate(mlp_lunar, "LunarLander-v3", 5, seed=1, n_envs=5)
    assert not np.array_equal(a.returns, det.returns)
    c = evaluate(mlp_lunar, "LunarLander-v3", 5, seed=2, deterministic=False)
    assert not np.array_equal(a.returns[1:], c.returns[:-1])  # episode i has its own draws


def test_random_return_is_seeded():
    a = random_return("CartPole-v1", 10, seed=0)
    b = random_return("CartPole-v1", 10, seed=0)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert 10 < a.mean < 50  # random CartPole lasts about 22 steps


def test_eval_result():
    r = evaluate(get_expert("heuristic", "CartPole-v1"), "cartpole", 3, seed=7)
    assert isinstance(r, EvalResult) and r.env_id == "CartPole-v1" and r.n_episodes == 3
    assert r.mean == pytest.approx(float(np.mean(r.returns))) and r.std >= 0
    d = r.to_dict()
    assert d["returns"] == [float(x) for x in r.returns] and d["seed"] == 7
    assert d["mean"] == r.mean and d["n_episodes"] == 3


def test_rollout_records_episodes():
    pol = get_expert("heuristic", "Acrobot-v1")
    ret, ln, traces = rollout("Acrobot-v1", pol, 3, 0, n_envs=2, record=True)
    assert traces is not None and len(traces) == 3
    for i, t in enumerate(traces):
        assert t["observations"].shape == (ln[i] + 1, 6) and t["actions"].shape == (ln[i],)
        assert t["rewards"].sum() == ret[i]
        assert t["terminated"] != t["truncated"]


def test_rollout_errors():
    pol = RandomPolicy(3)
    with pytest.raises(CkilError, match="n_episodes must be >= 1"):
        evaluate(pol, "Acrobot-v1", 0)
    with pytest.raises(CkilError, match="policy has 3 actions but environment CartPole-v1 has 2"):
        evaluate(pol, "CartPole-v1", 1)
    with pytest.raises(CkilError, match="n_envs must be >= 1, got 0"):
        evaluate(pol, "Acrobot-v1", 2, n_envs=0)
    with pytest.raises(CkilError, match="unknown environment"):
        evaluate(pol, "NoSuchEnv-v0", 1)


def test_worker_processes_change_speed_not_numbers():
    from ckil.evaluation import rollout
    from ckil.experts import get_expert

    expert = get_expert("heuristic", "MountainCar-v0")
    one = rollout("MountainCar-v0", expert, 6, 3, epsilon=0.3, record=True)
    two = rollout("MountainCar-v0", expert, 6, 3, epsilon=0.3, record=True, n_workers=2, n_envs=2)
    np.testing.assert_array_equal(one[0], two[0])
    for a, b in zip(one[2], two[2]):
        np.testing.assert_array_equal(a["actions"], b["actions"])
