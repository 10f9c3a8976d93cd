"""The SB3 expert loader (``sb3:[algo:]PATH``) on tiny SB3 models the test builds."""

import sys

import numpy as np
import pytest
import stable_baselines3 as sb3  # part of the dev extra: CI runs these tests, never skips them
import torch

from ckil.cli import main
from ckil.data import load_dataset
from ckil.errors import CkilError
from ckil.experts import collect, get_expert
from ckil.experts.sb3 import SB3Expert


def _model(algo, path):
    """A small CartPole model whose weights are moved off the initialisation (so that its
    actions depend on the state), saved as an SB3 zip."""
    kw = {"policy_kwargs": {"net_arch": [16]}}
    model = getattr(sb3, algo.upper())("MlpPolicy", "CartPole-v1", seed=0, device="cpu", **kw)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.policy.parameters():
            p.add_(torch.randn(p.shape, generator=gen))
    model.save(path)
    return model


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("sb3")
    return {a: (_model(a, d / f"{a}.zip"), d / f"{a}.zip") for a in ("dqn", "ppo", "a2c")}


STATES = np.random.default_rng(0).normal(0, 1, size=(300, 4))


@pytest.mark.parametrize("algo", ["dqn", "ppo", "a2c"])
@pytest.mark.parametrize("named", [True, False])
def test_loaded_expert_acts_like_the_model(models, algo, named):
    model, path = models[algo]
    spec = f"sb3:{algo}:{path}" if named else f"sb3:{path}"  # unnamed: DQN, PPO, A2C tried in turn
    expert = get_expert(spec, "CartPole-v1")
    assert isinstance(expert, SB3Expert)
    # Unnamed, an A2C zip loads as PPO (tried first; the same actor-critic policy class), and
    # acts identically: the contract is the actions and probabilities below.
    loaded_as = algo if named or algo != "a2c" else "ppo"
    assert type(expert.model).__name__ == loaded_as.upper()
    assert (expert.obs_dim, expert.n_actions) == (4, 2)
    want, _ = model.predict(STATES.astype(np.float32), deterministic=True)
    got = expert.predict(STATES)
    np.testing.assert_array_equal(got, want)
    assert 0.1 < got.mean() < 0.9  # both actions occur: the comparison is not vacuous
    assert int(expert.predict(STATES[0])) == want[0]
    p = expert.action_probabilities(STATES)
    assert p.shape == (300, 2)
    np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-6)
    if algo == "dqn":  # one-hot argmax Q
        np.testing.assert_array_equal(p, np.eye(2)[want])
    else:
        obs_t, _ = model.policy.obs_to_tensor(STATES.astype(np.float32))
        with torch.no_grad():
            ref = model.policy.get_distribution(obs_t).distribution.probs.numpy()
        np.testing.assert_allclose(p, ref, rtol=1e-6)
        assert np.all(np.argmax(p, 1) == want)


def test_collect_and_cli_with_an_sb3_expert(models, tmp_path, capsys):
    model, path = models["ppo"]
    demos = collect("CartPole-v1", f"sb3:{path}", 2, seed=3)
    for ep in demos:
        want, _ = model.predict(ep.observations[:-1].astype(np.float32), deterministic=True)
        np.testing.assert_array_equal(ep.actions, want)
    out = tmp_path / "d.npz"
    argv = ["collect", "--env", "cartpole", "--expert", f"sb3:ppo:{path}", "--episodes", "2"]
    assert main([*argv, "--seed", "3", "--out", str(out)]) == 0
    back = load_dataset(out)
    for a, b in zip(back, demos):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.observations, b.observations)


def test_sb3_errors(models, tmp_path, capsys, monkeypatch):
    with pytest.raises(FileNotFoundError, match="SB3 model file not found"):
        get_expert(f"sb3:{tmp_path / 'missing.zip'}", "CartPole-v1")
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(CkilError, match=r"could not load .*junk.zip as an SB3 model \(dqn: "):
        get_expert(f"sb3:{junk}", "CartPole-v1")
    argv = ["collect", "--env", "cartpole", "--episodes", "1", "--out", str(tmp_path / "x.npz")]
    assert main([*argv, "--expert", f"sb3:{tmp_path / 'missing.zip'}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ckil: error:") and "missing.zip" in err and err.count("\n") == 1
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    with pytest.raises(CkilError, match=r"\[sb3\] extra"):
        get_expert(f"sb3:{models['dqn'][1]}", "CartPole-v1")
