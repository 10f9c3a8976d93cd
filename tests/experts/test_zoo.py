"""Shipped zoo experts: offline loading without SB3, short evaluations, cards, conversion."""

from __future__ import annotations

import json
import socket
import sys

import numpy as np
import pytest

from ckil.envs import make_env
from ckil.errors import CkilError
from ckil.evaluation import rollout
from ckil.experts import collect, get_expert
from ckil.experts.zoo import ZOO_ENVS, zoo_card, zoo_epsilon, zoo_file
from ckil.policies import MLPPolicy, load_policy

# Loose floors for 5 evaluation episodes (the cards' 300-episode targets are much higher).
FLOORS = {
    "CartPole-v1": 450.0,
    "Acrobot-v1": -130.0,
    "LunarLander-v3": 150.0,
    "MountainCar-v0": -160.0,
}


@pytest.fixture
def offline(monkeypatch):
    """No stable_baselines3 import and no sockets while the expert loads and acts."""
    for name in list(sys.modules):
        if name == "stable_baselines3" or name.startswith("stable_baselines3."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)

    def no_network(*args, **kwargs):
        raise AssertionError("the zoo expert tried to open a network connection")

    monkeypatch.setattr(socket, "socket", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)


@pytest.mark.parametrize("env_id", ZOO_ENVS)
def test_shipped_expert_loads_offline_and_acts(env_id, offline):
    with pytest.raises(ImportError):
        import stable_baselines3  # noqa: F401
    expert = get_expert("zoo", env_id)
    env = make_env(env_id)
    obs, _ = env.reset(seed=0)
    env.close()
    a = expert.predict(np.asarray(obs))
    assert a.shape == () and 0 <= int(a) < env.action_space.n
    p = expert.action_probabilities(np.stack([obs, obs]))
    assert p.shape == (2, env.action_space.n)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)


@pytest.mark.parametrize("env_id", ZOO_ENVS)
def test_short_evaluation_meets_loose_floor(env_id):
    returns, _, _ = rollout(
        env_id, get_expert("zoo", env_id), 5, seed=10_000, n_envs=5, epsilon=zoo_epsilon(env_id)
    )
    assert returns.mean() >= FLOORS[env_id], returns


@pytest.mark.parametrize("env_id", ZOO_ENVS)
def test_card_describes_the_shipped_file(env_id):
    card = zoo_card(env_id)
    assert card["env_id"] == env_id
    ev = card["evaluation"]
    assert ev["episodes"] == 300 and ev["seeds"] == "10000..10299"
    for key in ("mean_return", "std_return", "mean_length"):
        assert np.isfinite(ev[key])
    for key in ("algorithm", "hyperparameters", "training_steps", "seed"):
        assert key in card
    if card["algorithm"] == "heuristic":
        assert card["epsilon"] == 0.05
        return
    assert card["conversion_check"]["agreement"] >= 0.999
    assert card["conversion_check"]["perturbed_agreement"] >= 0.999
    pol = load_policy(zoo_file(env_id))
    assert list(pol.hidden) == card["network"]["hidden"]
    assert pol.activation == card["network"]["activation"]
    assert pol.obs_clip == card["network"]["obs_clip"]
    assert (pol.obs_clip is not None) == card["normalize"]


def test_zoo_mountaincar_collects_with_epsilon_005():
    ds = collect("MountainCar-v0", "zoo", 2, seed=0)
    assert ds.metadata["epsilon"] == 0.05
    plain = collect("MountainCar-v0", "zoo", 2, seed=0, epsilon=0.0)
    assert plain.metadata["epsilon"] == 0.0
    assert collect("CartPole-v1", "zoo", 1, seed=0).metadata["epsilon"] == 0.0
    # The perturbation changes some actions relative to the unperturbed heuristic.
    a1 = np.concatenate([ep.actions for ep in ds.episodes])
    h = get_expert("heuristic", "MountainCar-v0")
    obs = np.concatenate([ep.observations[:-1] for ep in ds.episodes])
    assert 0 < np.mean(a1 != h.predict(obs)) < 0.1


def test_zoo_expert_unknown_env():
    with pytest.raises(CkilError, match="no zoo expert"):
        get_expert("zoo", "Pendulum-v1")


def test_obs_clip_roundtrip_and_old_files(tmp_path):
    pol = MLPPolicy(2, 3, (4,), "tanh", np.zeros(2), np.ones(2), obs_clip=1.5)
    x = np.array([[100.0, -100.0]])
    clipped = pol.scores(x)
    np.testing.assert_allclose(clipped, pol.scores(np.array([[1.5, -1.5]])), rtol=1e-6)
    back = load_policy(pol.save(tmp_path / "p.safetensors"))
    assert back.obs_clip == 1.5
    np.testing.assert_allclose(back.scores(x), clipped, rtol=1e-6)
    plain = load_policy(MLPPolicy(2, 3, (4,)).save(tmp_path / "q.safetensors"))
    assert plain.obs_clip is None
    with pytest.raises(ValueError, match="obs_clip"):
        MLPPolicy(2, 3, obs_clip=0.0)


# ---------------------------------------------------------------- needs SB3
def _random_states(n, dim, seed=0):
    return np.random.default_rng(seed).normal(0, 2, size=(n, dim))


@pytest.mark.parametrize("algo", ["dqn", "ppo", "a2c"])
def test_conversion_reproduces_sb3_actions(algo):
    import stable_baselines3 as sb3
    import torch
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from ckil.experts.zoo_train import convert_sb3_policy

    env = make_vec_env("Acrobot-v1", n_envs=1, seed=0)
    if algo == "a2c":
        env = VecNormalize(env)
        rng = np.random.default_rng(1)
        env.obs_rms.mean = rng.normal(size=6)
        env.obs_rms.var = rng.uniform(0.001, 2.0, size=6)
    kwargs = {"policy_kwargs": {"net_arch": [32, 16]}} if algo == "dqn" else {}
    model = getattr(sb3, algo.upper())("MlpPolicy", env, seed=0, device="cpu", **kwargs)
    with torch.no_grad():  # move the weights away from the initialisation's symmetries
        for p in model.policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    pol = convert_sb3_policy(model, "Acrobot-v1")
    assert pol.activation == ("relu" if algo == "dqn" else "tanh")
    raw = _random_states(2000, 6)
    x = env.normalize_obs(raw) if algo == "a2c" else raw
    ref, _ = model.predict(x.astype(np.float32), deterministic=True)
    assert np.mean(ref == pol.predict(raw)) >= 0.999
    if algo == "a2c":
        assert pol.obs_clip == 10.0
        # Clipping matters for far-out states: compare there too.
        far = raw * 50
        ref_far, _ = model.predict(env.normalize_obs(far).astype(np.float32), deterministic=True)
        assert np.mean(ref_far == pol.predict(far)) >= 0.999
    if algo != "dqn":
        obs_t = torch.as_tensor(x, dtype=torch.float32)
        probs = model.policy.get_distribution(obs_t).distribution.probs.detach().numpy()
        np.testing.assert_allclose(pol.action_probabilities(raw), probs, atol=1e-5)


def test_train_resumes_from_checkpoint(tmp_path, caplog):
    from ckil.experts.zoo_train import load_checkpoint, train_expert

    caplog.set_level("INFO", logger="ckil.experts")
    kw = dict(checkpoint_every=512, progress=False, eval_episodes=3)
    first = train_expert("CartPole-v1", tmp_path, total_steps=1024, **kw)
    assert first["training_steps"] == 1024
    assert [(g["from_step"], g["to_step"]) for g in first["training_segments"]] == [(0, 1024)]
    ck = load_checkpoint(tmp_path / "CartPole-v1" / "checkpoint.pt")
    assert ck["num_timesteps"] == 1024 and ck["replay"]["pos"] == 1024
    second = train_expert("CartPole-v1", tmp_path, total_steps=2048, **kw)
    assert second["training_steps"] == 2048
    segs = [(g["from_step"], g["to_step"]) for g in second["training_segments"]]
    assert segs == [(0, 1024), (1024, 2048)]
    assert any("resuming CartPole-v1" in m for m in caplog.messages)
    card = json.loads((tmp_path / "CartPole-v1" / "CartPole-v1.json").read_text())
    assert card["training_steps"] == 2048
    with pytest.raises(CkilError, match="other hyperparameters or seed"):
        train_expert("CartPole-v1", tmp_path, total_steps=4096, seed=5, **kw)


def test_experts_cli_list_and_errors(capsys, monkeypatch):
    from ckil.cli import main

    assert main(["experts", "list", "--json"]) == 0
    cards = json.loads(capsys.readouterr().out)["experts"]
    assert sorted(cards) == sorted(ZOO_ENVS)
    assert main(["experts", "train", "MountainCar-v0", "--no-progress"]) == 2
    assert "no zoo hyperparameters for MountainCar-v0" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    assert main(["experts", "train", "cartpole", "--no-progress"]) == 2
    assert "[sb3] extra" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ZOO_ENVS)
def test_card_numbers_are_reproduced(env_id):
    from ckil.experts.zoo import measure_zoo_expert

    m = measure_zoo_expert(env_id, 300)
    ev = zoo_card(env_id)["evaluation"]
    for key in ("mean_return", "std_return", "mean_length"):
        assert m[key] == pytest.approx(ev[key], abs=1e-6), key
