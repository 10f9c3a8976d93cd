"""Episode / Dataset construction, validation errors and from_arrays layouts."""

import numpy as np
import pytest

from ckil.data import Dataset, Episode, from_arrays
from ckil.errors import DataError


def _obs(n, d=2, start=0.0):
    return start + np.arange(n * d, dtype=np.float64).reshape(n, d)


# ------------------------------------------------------------------------- Episode
def test_episode_fields_are_copied_and_read_only():
    obs = _obs(4)
    acts = np.array([0, 1, 1])
    ep = Episode(obs, acts, np.ones(3), terminated=True)
    assert ep.observations.dtype == np.float64 and ep.actions.dtype == np.int64
    assert len(ep) == 3 and ep.obs_dim == 2 and ep.total_reward == 3.0
    obs[0, 0] = 99.0  # the caller's array is not shared
    assert ep.observations[0, 0] == 0.0
    for arr in (ep.observations, ep.actions, ep.rewards):
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 1


def test_episode_is_frozen():
    ep = Episode(_obs(3), [0, 1])
    with pytest.raises(AttributeError):
        ep.terminated = True  # type: ignore[misc]


def test_episode_accepts_integral_floats_and_flattens_observations():
    ep = Episode(np.zeros((3, 2, 2)), np.array([1.0, 0.0]))
    assert ep.actions.dtype == np.int64 and ep.actions.tolist() == [1, 0]
    assert ep.observations.shape == (3, 4)
    assert Episode(np.zeros(3), [0, 0]).observations.shape == (3, 1)


def test_terminated_wins_over_truncated():
    ep = Episode(_obs(3), [0, 1], terminated=True, truncated=True)
    assert ep.terminated and not ep.truncated


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_episode_rejects_non_finite_observations(bad):
    obs = _obs(4)
    obs[2, 1] = bad
    with pytest.raises(DataError, match=r"observations contain NaN or inf \(first at step 2\)"):
        Episode(obs, [0, 1, 0])


def test_episode_rejects_non_integer_actions():
    with pytest.raises(DataError, match="actions must be integers, got dtype float64"):
        Episode(_obs(3), np.array([0.5, 1.0]))
    with pytest.raises(DataError, match="actions must be integers"):
        Episode(_obs(3), np.array([np.nan, 1.0]))
    with pytest.raises(DataError, match="actions must be integers"):
        Episode(_obs(3), np.array(["a", "b"]))


def test_episode_rejects_negative_actions():
    with pytest.raises(DataError, match="actions must be >= 0, got -1"):
        Episode(_obs(3), [0, -1])


def test_episode_rejects_empty():
    with pytest.raises(DataError, match="episode is empty"):
        Episode(_obs(1), np.zeros(0, np.int64))


def test_episode_rejects_length_mismatch():
    with pytest.raises(DataError, match="length mismatch: 3 observations for 3 actions"):
        Episode(_obs(3), [0, 1, 0])
    with pytest.raises(DataError, match="length mismatch: rewards has shape"):
        Episode(_obs(3), [0, 1], rewards=[1.0])


def test_episode_rejects_non_finite_rewards():
    with pytest.raises(DataError, match="rewards contain NaN or inf"):
        Episode(_obs(3), [0, 1], rewards=[1.0, np.nan])


def test_episode_rejects_complex_observations():
    with pytest.raises(DataError, match="observations must be real numbers"):
        Episode(_obs(3).astype(complex), [0, 1])


# ------------------------------------------------------------------------- Dataset
def test_dataset_views(toy_dataset):
    ds = toy_dataset
    assert len(ds) == 3 and ds.n_steps == 12 and ds.obs_dim == 2 and ds.n_actions == 3
    s, a = ds.all_states_actions()
    assert s.shape == (12, 2) and a.shape == (12,)
    np.testing.assert_array_equal(s[:4], ds[0].observations[:-1])
    np.testing.assert_array_equal(ds.returns(), [4.0, 3.0, 5.0])
    summary = ds.summary()
    assert summary["terminated"] == 2 and summary["truncated"] == 1
    assert summary["steps"] == 12 and summary["mean_return"] == pytest.approx(4.0)
    assert [len(ep) for ep in ds] == [4, 3, 5]


def test_dataset_rejects_no_episodes():
    with pytest.raises(DataError, match="dataset has no episodes"):
        Dataset((), 2)


def test_dataset_rejects_observation_shape_differing_between_episodes():
    eps = (Episode(_obs(3, 2), [0, 1]), Episode(_obs(3, 2), [0, 1]), Episode(_obs(3, 3), [0, 1]))
    with pytest.raises(
        DataError, match=r"episode 2: field 'observations' has dimension 3, but episode 0 has 2"
    ):
        Dataset(eps, 2)


def test_dataset_rejects_out_of_range_actions():
    eps = (Episode(_obs(3), [0, 1]), Episode(_obs(4), [0, 1, 2]))
    with pytest.raises(
        DataError, match=r"episode 1: field 'actions' has value 2 at step 2, out of range for 2"
    ):
        Dataset(eps, 2)


def test_dataset_rejects_wrong_obs_dim_and_non_episodes():
    with pytest.raises(DataError, match="differs from obs_dim 5"):
        Dataset((Episode(_obs(3), [0, 1]),), 2, obs_dim=5)
    with pytest.raises(DataError, match="episode 0: expected an Episode, got tuple"):
        Dataset(((np.zeros((3, 2)), [0, 1]),), 2)  # type: ignore[arg-type]
    with pytest.raises(DataError, match="n_actions must be >= 1"):
        Dataset((Episode(_obs(3), [0, 0]),), 0)


def test_sample_episodes_is_deterministic_given_seed():
    eps = tuple(Episode(_obs(3, start=10.0 * i), [0, 1]) for i in range(20))
    ds = Dataset(eps, 2)
    a = ds.sample_episodes(5, seed=3)
    b = ds.sample_episodes(5, seed=3)
    idx_a = a.metadata["subset_indices"]
    assert idx_a == b.metadata["subset_indices"] and len(set(idx_a)) == 5
    assert idx_a == sorted(idx_a)
    for ea, i in zip(a, idx_a):
        assert ea is ds[i]
    draws = {tuple(ds.sample_episodes(5, seed=s).metadata["subset_indices"]) for s in range(10)}
    assert len(draws) > 1
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    assert (
        ds.sample_episodes(4, rng_a).metadata["subset_indices"]
        == ds.sample_episodes(4, rng_b).metadata["subset_indices"]
    )
    with pytest.raises(DataError, match="cannot draw 21 episodes from a pool of 20"):
        ds.sample_episodes(21, seed=0)


def test_check_env_accepts_matching_and_refuses_mismatched_spaces(cartpole_demos):
    from ckil.envs import make_env

    env = make_env("CartPole-v1")
    try:
        cartpole_demos.check_env(env)
    finally:
        env.close()
    env = make_env("Acrobot-v1")
    try:
        with pytest.raises(
            DataError, match="dataset has 2 actions but environment Acrobot-v1 has 3"
        ):
            cartpole_demos.check_env(env)
    finally:
        env.close()
    three_actions = Dataset((Episode(_obs(3, 4), [0, 2]),), 3)
    env = make_env("Acrobot-v1")
    try:
        with pytest.raises(
            DataError,
            match="dataset observations have dimension 4 but environment Acrobot-v1 has 6",
        ):
            three_actions.check_env(env)
    finally:
        env.close()


def test_check_env_refuses_continuous_actions():
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    try:
        with pytest.raises(DataError, match="non-discrete action space"):
            Dataset((Episode(_obs(3, 3), [0, 1]),), 2).check_env(env)
    finally:
        env.close()


# ---------------------------------------------------------------------- from_arrays
def _flat_arrays():
    """Two episodes of lengths 3 (terminal) and 2 (time limit); obs with a final row each."""
    ep0 = _obs(4, start=0.0)
    ep1 = _obs(3, start=100.0)
    acts = np.array([0, 1, 0, 1, 1])
    return ep0, ep1, acts


def test_from_arrays_with_final_rows_and_episode_lengths():
    ep0, ep1, acts = _flat_arrays()
    ds = from_arrays(np.concatenate([ep0, ep1]), acts, episode_lengths=[3, 2], env_id="X")
    assert [len(ep) for ep in ds] == [3, 2] and ds.env_id == "X" and ds.n_actions == 2
    np.testing.assert_array_equal(ds[0].observations, ep0)
    np.testing.assert_array_equal(ds[1].observations, ep1)
    # Without flags an episode end is not known to be terminal.
    assert all(ep.truncated and not ep.terminated for ep in ds)


def test_from_arrays_with_next_observations_and_flags():
    ep0, ep1, acts = _flat_arrays()
    obs = np.concatenate([ep0[:-1], ep1[:-1]])
    nxt = np.concatenate([ep0[1:], ep1[1:]])
    ds = from_arrays(
        obs,
        acts,
        terminated=[0, 0, 1, 0, 0],
        truncated=[0, 0, 0, 0, 1],
        next_observations=nxt,
        rewards=np.arange(5.0),
        n_actions=4,
    )
    assert [len(ep) for ep in ds] == [3, 2] and ds.n_actions == 4
    np.testing.assert_array_equal(ds[0].observations, ep0)
    np.testing.assert_array_equal(ds[1].observations, ep1)
    assert ds[0].terminated and not ds[0].truncated
    assert ds[1].truncated and not ds[1].terminated
    np.testing.assert_array_equal(ds[1].rewards, [3.0, 4.0])


def test_from_arrays_flags_with_final_rows_and_unfinished_tail():
    ep0, ep1, acts = _flat_arrays()
    ds = from_arrays(np.concatenate([ep0, ep1]), acts, terminated=[0, 0, 1, 0, 0])
    # The steps after the last flag form a final episode that the recording cut short.
    assert [len(ep) for ep in ds] == [3, 2]
    assert ds[0].terminated and ds[1].truncated and not ds[1].terminated
    np.testing.assert_array_equal(ds[1].observations, ep1)


def test_from_arrays_single_episode_without_boundaries():
    ds = from_arrays(_obs(5), [0, 1, 2, 1])
    assert len(ds) == 1 and len(ds[0]) == 4 and ds.n_actions == 3


def test_from_arrays_errors():
    ep0, ep1, acts = _flat_arrays()
    obs = np.concatenate([ep0, ep1])
    with pytest.raises(DataError, match="final observation of each episode is missing"):
        from_arrays(obs[:5], acts, episode_lengths=[3, 2])
    with pytest.raises(DataError, match="length mismatch: observations has 6 rows; expected"):
        from_arrays(obs[:6], acts, episode_lengths=[3, 2])
    with pytest.raises(DataError, match="length mismatch: episode_lengths sum to 4, actions has 5"):
        from_arrays(obs, acts, episode_lengths=[3, 1])
    with pytest.raises(DataError, match="episode_lengths must all be positive"):
        from_arrays(obs, acts, episode_lengths=[5, 0])
    with pytest.raises(DataError, match="length mismatch: terminated has 4 entries, actions has 5"):
        from_arrays(obs, acts, terminated=[0, 0, 1, 0])
    with pytest.raises(DataError, match="length mismatch: rewards has 2 entries"):
        from_arrays(obs, acts, episode_lengths=[3, 2], rewards=[1.0, 2.0])
    with pytest.raises(DataError, match="length mismatch: next_observations has 4 rows"):
        from_arrays(obs[:5], acts, next_observations=obs[:4])
    with pytest.raises(DataError, match="length mismatch: observations has 7 rows, actions has 5"):
        from_arrays(obs, acts, next_observations=obs[:5])
    with pytest.raises(DataError, match="actions is empty"):
        from_arrays(obs[:0], np.zeros(0, np.int64))
    with pytest.raises(DataError, match="actions must be a 1-D array"):
        from_arrays(obs, acts[:, None])


def test_from_arrays_errors_name_the_episode():
    ep0, ep1, acts = _flat_arrays()
    obs = np.concatenate([ep0, ep1])
    obs[5, 0] = np.nan  # row 1 of episode 1
    with pytest.raises(DataError, match=r"episode 1: observations contain NaN or inf"):
        from_arrays(obs, acts, episode_lengths=[3, 2])
    bad = acts.astype(np.float64)
    bad[4] = 0.5
    with pytest.raises(DataError, match="actions must be integers"):
        from_arrays(np.concatenate([ep0, ep1]), bad, episode_lengths=[3, 2])
    with pytest.raises(DataError, match=r"episode 1: field 'actions' has value 1 .* for 1 actions"):
        from_arrays(
            np.concatenate([ep0, ep1]), [0, 0, 0, 0, 1], episode_lengths=[3, 2], n_actions=1
        )
