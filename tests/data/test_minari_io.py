"""Minari import/export round trip in a temporary MINARI_DATASETS_PATH (no network)."""

import numpy as np
import pytest

pytest.importorskip("minari")
pytest.importorskip("h5py")  # Minari's default storage backend, part of the [minari] extra

from ckil.data import Dataset, Episode, from_minari, to_minari
from ckil.errors import CkilError, DataError
from ckil.experts import collect

# Minari warns about metadata these small test datasets leave out on purpose.
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _assert_same(a, b):
    assert len(a) == len(b) and a.n_actions == b.n_actions and a.obs_dim == b.obs_dim
    for ea, eb in zip(a, b):
        np.testing.assert_array_equal(ea.observations, eb.observations)
        np.testing.assert_array_equal(ea.actions, eb.actions)
        np.testing.assert_array_equal(ea.rewards, eb.rewards)
        assert (ea.terminated, ea.truncated) == (eb.terminated, eb.truncated)


@pytest.fixture(scope="module")
def mixed_cartpole():
    """Terminal (random-policy) and time-limit (expert) CartPole episodes."""
    rnd = collect("CartPole-v1", "random", 2, seed=0)
    exp = collect("CartPole-v1", "heuristic", 1, seed=5)
    return Dataset((*rnd.episodes, *exp.episodes), 2, env_id="CartPole-v1")


def test_round_trip_with_environment(minari_root, mixed_cartpole):
    assert [ep.terminated for ep in mixed_cartpole] == [True, True, False]
    mds = to_minari(mixed_cartpole, "ckil/cartpole-test-v0", author="tests")
    assert mds.total_episodes == 3 and (minari_root / "ckil" / "cartpole-test-v0").exists()
    back = from_minari("ckil/cartpole-test-v0")
    _assert_same(mixed_cartpole, back)
    assert back.env_id == "CartPole-v1"
    assert back.metadata["minari_id"] == "ckil/cartpole-test-v0"
    assert back[2].truncated and not back[2].terminated
    # a handle to an open Minari dataset works as well
    _assert_same(mixed_cartpole, from_minari(mds, env_id="cartpole"))


def test_round_trip_without_environment(toy_dataset):
    to_minari(toy_dataset, "toy-v0")
    back = from_minari("toy-v0")
    _assert_same(toy_dataset, back)
    assert back.env_id is None and back.n_actions == 3


def test_missing_rewards_are_refused_unless_filled():
    ds = Dataset((Episode(np.zeros((3, 2)), [0, 1], terminated=True),), 2)
    with pytest.raises(DataError, match="episode 0: field 'rewards' is missing"):
        to_minari(ds, "norew-v0")
    to_minari(ds, "norew-v0", fill_rewards=0.0)
    back = from_minari("norew-v0")
    np.testing.assert_array_equal(back[0].rewards, [0.0, 0.0])
    assert back[0].terminated


def test_export_errors(toy_dataset):
    to_minari(toy_dataset, "dup-v0")
    with pytest.raises(CkilError, match=r"cannot write Minari dataset 'dup-v0'.*already exists"):
        to_minari(toy_dataset, "dup-v0")
    bad = Dataset((Episode(np.zeros((3, 3)), [0, 1], [1.0, 1.0]),), 2, env_id="CartPole-v1")
    with pytest.raises(DataError, match="dimension 3 but environment CartPole-v1 has 4"):
        to_minari(bad, "bad-v0")


def test_missing_dataset():
    with pytest.raises(FileNotFoundError, match="Minari dataset 'nope-v0' not found locally"):
        from_minari("nope-v0")


def _write_raw(dataset_id, obs_space, act_space, episodes):
    import minari
    from minari.data_collector import EpisodeBuffer

    buffers = [EpisodeBuffer(id=i, **ep) for i, ep in enumerate(episodes)]
    minari.create_dataset_from_buffers(
        dataset_id, buffers, observation_space=obs_space, action_space=act_space
    )


def _raw_episode(T, d=2, term_at=None, action=0.0):
    term = [False] * T
    if term_at is not None:
        term[term_at] = True
    return dict(
        observations=np.zeros((T + 1, d)),
        actions=np.full(T, action),
        rewards=[1.0] * T,
        terminations=term,
        truncations=[False] * T,
    )


def test_import_refuses_what_ckil_cannot_represent():
    import gymnasium as gym

    box = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
    _write_raw("cont-v0", box, gym.spaces.Box(-1.0, 1.0, (1,)), [_raw_episode(3)])
    with pytest.raises(DataError, match=r"'cont-v0' has action space Box.*ckil needs Discrete"):
        from_minari("cont-v0")
    _write_raw("start-v0", box, gym.spaces.Discrete(2, start=1), [_raw_episode(3, action=1)])
    with pytest.raises(DataError, match="Discrete actions starting at 1"):
        from_minari("start-v0")
    _write_raw(
        "early-v0", box, gym.spaces.Discrete(2), [_raw_episode(3), _raw_episode(4, term_at=1)]
    )
    with pytest.raises(
        DataError, match="episode 1: field 'terminations'/'truncations' is set at step 1"
    ):
        from_minari("early-v0")
    nan_ep = _raw_episode(3)
    nan_ep["observations"][2, 0] = np.nan
    _write_raw("nan-v0", box, gym.spaces.Discrete(2), [nan_ep])
    with pytest.raises(DataError, match="'nan-v0': episode 0: observations contain NaN or inf"):
        from_minari("nan-v0")


def test_unterminated_last_step_imports_as_truncated():
    import gymnasium as gym

    box = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
    _write_raw(
        "open-v0", box, gym.spaces.Discrete(2), [_raw_episode(3), _raw_episode(2, term_at=1)]
    )
    back = from_minari("open-v0")
    assert back[0].truncated and not back[0].terminated
    assert back[1].terminated and not back[1].truncated
