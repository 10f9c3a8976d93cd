"""Policies: predict shapes, save/load round trips, refusal of foreign files."""

import json

import numpy as np
import pytest

from ckil.envs import mountaincar_grid
from ckil.errors import FormatError
from ckil.policies import MLPPolicy, RandomPolicy, TabularPolicy, load_policy, read_policy_header


@pytest.fixture
def mlp():
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(1)
        return MLPPolicy(
            4, 3, (16, 8), "tanh", obs_mean=np.arange(4.0), obs_std=np.full(4, 2.0), temperature=0.5
        )


@pytest.fixture
def tabular():
    rng = np.random.default_rng(0)
    table = rng.dirichlet(np.ones(3), size=225)
    return TabularPolicy(table, mountaincar_grid(15), algo="test", config={"a": 1})


def _obs(n, d, seed=0):
    return np.random.default_rng(seed).normal(size=(n, d))


def test_mlp_predict_shapes(mlp):
    x = _obs(10, 4)
    a = mlp.predict(x)
    assert a.shape == (10,) and a.dtype == np.int64 and ((0 <= a) & (a < 3)).all()
    p = mlp.action_probabilities(x)
    assert p.shape == (10, 3) and p.dtype == np.float64
    np.testing.assert_allclose(p.sum(1), 1.0)
    np.testing.assert_array_equal(a, p.argmax(1))
    one = mlp.predict(x[0])
    assert one.shape == () and one.dtype == np.int64 and int(one) == a[0]
    assert mlp.action_probabilities(x[0]).shape == (1, 3)
    s = mlp.predict(x, deterministic=False, rng=np.random.default_rng(0))
    assert s.shape == (10,) and s.dtype == np.int64
    np.testing.assert_array_equal(
        s, mlp.predict(x, deterministic=False, rng=np.random.default_rng(0))
    )
    with pytest.raises(ValueError, match="expects observations of dimension 4, got 5"):
        mlp.predict(np.zeros(5))


def test_mlp_temperature_and_normalisation(mlp):
    import torch

    x = _obs(5, 4)
    z = mlp.net(torch.as_tensor((x - np.arange(4.0)) / 2.0, dtype=torch.float32)).detach().numpy()
    p = np.exp(z / 0.5)
    np.testing.assert_allclose(mlp.action_probabilities(x), p / p.sum(1, keepdims=True), rtol=1e-5)


def test_mlp_round_trip(tmp_path, mlp):
    mlp.algo, mlp.config = "bc", {"steps": 3}
    path = mlp.save(tmp_path / "sub" / "p.safetensors")
    back = load_policy(path)
    assert isinstance(back, MLPPolicy)
    assert (back.obs_dim, back.n_actions, back.hidden, back.activation) == (4, 3, (16, 8), "tanh")
    assert back.temperature == 0.5 and back.algo == "bc" and back.config == {"steps": 3}
    x = _obs(50, 4, seed=3)
    np.testing.assert_array_equal(back.action_probabilities(x), mlp.action_probabilities(x))
    np.testing.assert_array_equal(back.predict(x), mlp.predict(x))
    h = read_policy_header(path)
    assert h["format"] == "ckil-policy" and h["policy"]["kind"] == "mlp"
    assert back.ckil_version == h["ckil_version"]


def test_tabular_round_trip(tmp_path, tabular):
    x = np.stack([np.random.default_rng(1).uniform(-1.2, 0.6, 40), np.zeros(40)], 1)
    a = tabular.predict(x)
    assert a.shape == (40,) and a.dtype == np.int64
    np.testing.assert_array_equal(
        tabular.action_probabilities(x), tabular.table[mountaincar_grid(15).index(x)]
    )
    back = load_policy(tabular.save(tmp_path / "t.safetensors"))
    assert isinstance(back, TabularPolicy) and back.algo == "test" and back.config == {"a": 1}
    assert back.discretizer == tabular.discretizer
    np.testing.assert_array_equal(back.action_probabilities(x), tabular.action_probabilities(x))
    np.testing.assert_array_equal(back.predict(x), a)


def test_random_policy():
    pol = RandomPolicy(4, seed=0)
    a = pol.predict(np.zeros((1000, 3)))
    assert a.dtype == np.int64 and set(a.tolist()) == {0, 1, 2, 3}
    np.testing.assert_allclose(pol.action_probabilities(np.zeros((2, 3))), 0.25)
    assert pol.predict(np.zeros(3)).shape == ()


def test_loading_a_foreign_safetensors_file_is_refused(tmp_path):
    import torch
    from safetensors.torch import save_file

    path = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(path))
    with pytest.raises(FormatError, match="safetensors file but not a ckil policy"):
        load_policy(path)
    path2 = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(path2), metadata={"ckil": json.dumps({"format": "x"})})
    with pytest.raises(FormatError, match="is not a ckil policy file"):
        load_policy(path2)


def test_loading_random_bytes_is_refused(tmp_path):
    path = tmp_path / "junk.safetensors"
    path.write_bytes(np.random.default_rng(0).bytes(1000))
    with pytest.raises(FormatError, match="is not a ckil policy file"):
        load_policy(path)


def test_wrong_policy_format_version_and_kind(tmp_path, mlp):
    import torch
    from safetensors.torch import save_file

    header = json.loads(json.dumps({"format": "ckil-policy", "format_version": 99, "policy": {}}))
    path = tmp_path / "v99.safetensors"
    save_file({"w": torch.zeros(1)}, str(path), metadata={"ckil": json.dumps(header)})
    with pytest.raises(
        FormatError, match="policy format version 99; this ckil reads versions 1, 2"
    ):
        load_policy(path)
    header = {"format": "ckil-policy", "format_version": 1, "policy": {"kind": "tree"}}
    save_file({"w": torch.zeros(1)}, str(path), metadata={"ckil": json.dumps(header)})
    with pytest.raises(FormatError, match="unknown policy kind 'tree'"):
        load_policy(path)


def test_missing_policy_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="policy file not found"):
        load_policy(tmp_path / "nope.safetensors")


def test_malformed_ckil_headers_and_tensors(tmp_path, mlp):
    import torch
    from safetensors.torch import save_file

    path = tmp_path / "bad.safetensors"
    save_file({"w": torch.zeros(1)}, str(path), metadata={"ckil": "{not json"})
    with pytest.raises(FormatError, match="is not a ckil policy file"):
        load_policy(path)
    good = mlp.save(tmp_path / "good.safetensors")
    header = read_policy_header(good)
    save_file({"obs_mean": torch.zeros(4)}, str(path), metadata={"ckil": json.dumps(header)})
    with pytest.raises(FormatError, match="malformed mlp policy"):
        load_policy(path)
