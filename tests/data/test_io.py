"""The .npz dataset format: round trip, version check, malformed files."""

import json

import numpy as np
import pytest

from ckil.data import FORMAT_VERSION, Dataset, Episode, load_dataset, save_dataset
from ckil.errors import DataError, FormatError


def _assert_same(a, b):
    assert len(a) == len(b) and a.n_actions == b.n_actions and a.obs_dim == b.obs_dim
    assert a.env_id == b.env_id
    for ea, eb in zip(a, b):
        np.testing.assert_array_equal(ea.observations, eb.observations)
        np.testing.assert_array_equal(ea.actions, eb.actions)
        assert ea.terminated == eb.terminated and ea.truncated == eb.truncated
        if ea.rewards is None:
            assert eb.rewards is None
        else:
            np.testing.assert_array_equal(ea.rewards, eb.rewards)


def test_round_trip(tmp_path, toy_dataset):
    path = save_dataset(toy_dataset, tmp_path / "demo")
    assert path.name == "demo.npz" and path.exists()
    assert not list(tmp_path.glob("*.tmp*"))
    back = load_dataset(path)
    _assert_same(toy_dataset, back)
    assert back.metadata == {"source": "toy"}


def test_round_trip_collected(tmp_path, cartpole_demos):
    back = load_dataset(save_dataset(cartpole_demos, tmp_path / "cp.npz"))
    _assert_same(cartpole_demos, back)
    assert back.metadata["expert"] == "heuristic" and back.env_id == "CartPole-v1"


def test_round_trip_without_rewards(tmp_path):
    ds = Dataset((Episode(np.zeros((3, 2)), [0, 1]), Episode(np.ones((2, 2)), [1])), 2)
    back = load_dataset(save_dataset(ds, tmp_path / "x.npz"))
    _assert_same(ds, back)
    assert back.returns() is None


def _rewrite(path, **changes):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez(path, **arrays)


def test_wrong_format_version_is_refused(tmp_path, toy_dataset):
    path = save_dataset(toy_dataset, tmp_path / "d.npz")
    _rewrite(path, format_version=np.array(FORMAT_VERSION + 1))
    with pytest.raises(
        FormatError, match=f"dataset format version {FORMAT_VERSION + 1}; this ckil reads version"
    ):
        load_dataset(path)
    _rewrite(path, format_version=None)
    with pytest.raises(FormatError, match="format version -1"):
        load_dataset(path)


def test_not_a_ckil_file(tmp_path, toy_dataset):
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(FormatError, match="is not a ckil dataset"):
        load_dataset(other)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    with pytest.raises(FormatError, match=r"is not a ckil \.npz dataset"):
        load_dataset(garbage)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="dataset file not found"):
        load_dataset(tmp_path / "nope.npz")


def test_missing_keys_and_inconsistent_lengths(tmp_path, toy_dataset):
    path = save_dataset(toy_dataset, tmp_path / "d.npz")
    _rewrite(path, truncated=None)
    with pytest.raises(FormatError, match="lacks required keys: truncated"):
        load_dataset(path)
    path = save_dataset(toy_dataset, tmp_path / "d.npz")
    _rewrite(path, episode_lengths=np.array([4, 3, 4]))
    with pytest.raises(FormatError, match="episode_lengths do not match"):
        load_dataset(path)


def test_corrupted_values_name_the_episode(tmp_path, toy_dataset):
    path = save_dataset(toy_dataset, tmp_path / "d.npz")
    with np.load(path) as z:
        obs = z["observations"].copy()
    obs[6, 0] = np.inf  # episode 1 starts at row 5 (episode 0 has 4 + 1 rows)
    _rewrite(path, observations=obs)
    with pytest.raises(DataError, match=r"d\.npz: episode 1: observations contain NaN or inf"):
        load_dataset(path)
    path = save_dataset(toy_dataset, tmp_path / "d.npz")
    meta = json.dumps({"n_actions": 1, "env_id": None})
    _rewrite(path, metadata=np.array(meta))
    with pytest.raises(DataError, match="episode 0: field 'actions' has value"):
        load_dataset(path)
