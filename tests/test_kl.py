"""The one KL of ckil: its floor, and the held-out states it is computed on."""

import numpy as np
import pytest

from ckil.data import Dataset, Episode
from ckil.evaluation import KL_FLOOR, empirical_kl, held_out_states


class Fixed:
    def __init__(self, p):
        self.p = np.asarray(p, np.float64)
        self.n_actions = self.p.shape[0]

    def action_probabilities(self, x):
        return np.tile(self.p, (len(x), 1))


S = np.zeros((7, 2))


def test_kl_by_hand():
    p, q = [0.7, 0.2, 0.1], [0.5, 0.25, 0.25]
    slow = sum(a * np.log(a / b) for a, b in zip(p, q, strict=True))
    assert empirical_kl(Fixed(p), Fixed(q), S) == pytest.approx(slow, rel=1e-12)
    assert empirical_kl(Fixed(p), Fixed(p), S) == pytest.approx(0.0, abs=1e-15)


def test_floor_bounds_the_cost_of_a_ruled_out_action():
    eps = 0.05
    p = [1 - eps + eps / 3, eps / 3, eps / 3]
    q = [1.0, 0.0, 0.0]
    got = empirical_kl(Fixed(p), Fixed(q), S)
    z = 1 + 2 * KL_FLOOR
    slow = p[0] * np.log(p[0] / (1 / z)) + 2 * p[1] * np.log(p[1] / (KL_FLOOR / z))
    assert got == pytest.approx(slow, rel=1e-12)
    assert got < 0.1  # against 0.78 nats with a 1e-12 clip
    assert np.isinf(empirical_kl(Fixed(p), Fixed(q), S, floor=0.0))


def test_floor_is_checked():
    with pytest.raises(ValueError, match="floor"):
        empirical_kl(Fixed([1.0, 0.0]), Fixed([1.0, 0.0]), S[:, :1], floor=0.7)


def test_held_out_states_leave_out_the_training_episodes():
    eps = tuple(Episode(np.full((3, 1), float(i)), np.zeros(2, np.int64)) for i in range(10))
    pool = Dataset(eps, 2)
    s = held_out_states(pool, [2, 5], n_episodes=4, seed=1)
    ids = np.unique(s[:, 0]).astype(int)
    assert ids.size == 4 and not set(ids) & {2, 5}
    assert s.shape == (12, 1)
    assert np.array_equal(s, held_out_states(pool, [2, 5], n_episodes=4, seed=1))
    assert held_out_states(pool, range(8), n_episodes=100).shape == (6, 1)
    with pytest.raises(ValueError, match="held-out"):
        held_out_states(pool, range(10))


def test_held_out_states_defaults_and_draw_by_hand():
    """The documented draw: ``default_rng(seed).permutation(free)[:n_episodes]`` (at least
    one), in episode order, every observation of each; defaults 100 episodes, seed 0."""
    eps = tuple(
        Episode(np.full((i % 3 + 2, 1), float(i)), np.zeros(i % 3 + 1, np.int64))
        for i in range(130)
    )
    pool = Dataset(eps, 2)
    exclude = [0, 5, 7]
    free = np.array([i for i in range(130) if i not in exclude])

    def by_hand(n, seed):
        pick = np.sort(np.random.default_rng(seed).permutation(free)[:n])
        return np.concatenate([eps[i].observations for i in pick])

    np.testing.assert_array_equal(held_out_states(pool, exclude), by_hand(100, 0))
    np.testing.assert_array_equal(held_out_states(pool, exclude, 1, seed=3), by_hand(1, 3))
    np.testing.assert_array_equal(held_out_states(pool, exclude, 0, seed=3), by_hand(1, 3))
    with pytest.raises(ValueError, match=r"^no held-out episode: every episode of the pool"):
        held_out_states(pool, range(130))


class Fixed32(Fixed):
    def action_probabilities(self, x):
        return np.tile(self.p.astype(np.float32), (len(x), 1))


def test_kl_skips_actions_the_expert_never_takes_and_warns_nothing():
    import warnings

    p, q = [0.0, 0.6, 0.4], [0.2, 0.5, 0.3]
    slow = 0.6 * np.log(0.6 / 0.5) + 0.4 * np.log(0.4 / 0.3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert empirical_kl(Fixed(p), Fixed(q), S, floor=0) == pytest.approx(slow, rel=1e-12)
        # The raw KL (floor 0) of a policy that rules out an expert action is infinite.
        assert empirical_kl(Fixed([0.5, 0.5, 0.0]), Fixed([1.0, 0.0, 0.0]), S, floor=0) == np.inf
        # Floor 0 takes q as given: no renormalisation.
        raw = 0.6 * np.log(0.6 / 0.25) + 0.4 * np.log(0.4 / 0.25)
        got = empirical_kl(Fixed(p), Fixed([0.25, 0.25, 0.25]), S, floor=0)
        assert got == pytest.approx(raw, rel=1e-12)


def test_kl_is_computed_in_float64():
    p, q = np.float32([0.7, 0.2, 0.1]), np.float32([0.5, 0.25, 0.25])
    p64, q64 = p.astype(np.float64), q.astype(np.float64)
    slow = float((p64 * np.log(p64 / q64)).sum())
    assert empirical_kl(Fixed32(p), Fixed32(q), S) == pytest.approx(slow, rel=1e-13)


def test_kl_errors():
    with pytest.raises(ValueError, match=r"floor must be in \[0, 0.5\), got 0.5"):
        empirical_kl(Fixed([0.5, 0.5]), Fixed([0.5, 0.5]), S, floor=0.5)
    with pytest.raises(ValueError, match=r"differ in shape: \(7, 2\) vs \(7, 3\)"):
        empirical_kl(Fixed([0.5, 0.5]), Fixed([0.2, 0.3, 0.5]), S)
