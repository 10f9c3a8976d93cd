"""(s, a, s', a') tuples within episodes and every-k-th subsampling."""

import numpy as np
import pytest

from ckil.data import subsample, to_transitions
from ckil.errors import DataError


def _check_true_successors(ds, tr):
    """Every tuple's s, s', a, a' are the episode's own rows at t and t + 1."""
    for k in range(len(tr)):
        ep = ds[int(tr.episode[k])]
        t = int(tr.timestep[k])
        np.testing.assert_array_equal(tr.states[k], ep.observations[t])
        np.testing.assert_array_equal(tr.next_states[k], ep.observations[t + 1])
        assert tr.actions[k] == ep.actions[t]
        if t < len(ep) - 1:
            assert tr.has_next_action[k] and tr.next_actions[k] == ep.actions[t + 1]
        else:
            assert not tr.has_next_action[k] and tr.next_actions[k] == -1


def test_full_transitions(toy_dataset):
    ds = toy_dataset
    tr = to_transitions(ds)
    assert len(tr) == ds.n_steps == 12 and tr.obs_dim == 2 and tr.n_actions == 3
    _check_true_successors(ds, tr)
    # No tuple crosses an episode boundary: the last step of each episode has no a', and
    # its s' is that episode's final observation, not the next episode's first one.
    last = np.flatnonzero(~tr.has_next_action)
    np.testing.assert_array_equal(tr.episode[last], [0, 1, 2])
    np.testing.assert_array_equal(tr.timestep[last], [3, 2, 4])
    np.testing.assert_array_equal(tr.next_states[last[0]], ds[0].observations[-1])
    assert not np.array_equal(tr.next_states[last[0]], ds[1].observations[0])
    # terminated only for the last step of a truly terminal episode; truncated is not terminal
    np.testing.assert_array_equal(np.flatnonzero(tr.terminated), [last[0], last[2]])
    assert not tr.terminated[last[1]]
    np.testing.assert_array_equal(np.flatnonzero(tr.is_first), [0, 4, 7])


def test_quadruples_drop_only_the_last_steps(toy_dataset):
    q = to_transitions(toy_dataset).quadruples()
    assert len(q) == 12 - 3 and q.has_next_action.all() and (q.next_actions >= 0).all()
    sel = to_transitions(toy_dataset).select(np.array([0, 5]))
    assert len(sel) == 2 and sel.timestep.tolist() == [0, 1]


@pytest.mark.parametrize("stride,offset", [(2, 0), (3, 1), (4, 3), (5, 0)])
def test_every_kth_keeps_true_successor(toy_dataset, stride, offset):
    ds = toy_dataset
    tr = to_transitions(ds, stride=stride, offset=offset)
    expected = [(i, t) for i, ep in enumerate(ds) for t in range(offset, len(ep), stride)]
    assert list(zip(tr.episode.tolist(), tr.timestep.tolist())) == expected
    _check_true_successors(ds, tr)


def test_every_kth_on_collected_data(cartpole_demos):
    tr = subsample(cartpole_demos, 20)
    assert (tr.timestep % 20 == 0).all()
    _check_true_successors(cartpole_demos, tr)
    n = sum(len(range(0, len(ep), 20)) for ep in cartpole_demos)
    assert len(tr) == n


def test_random_offset_is_deterministic_with_seed(toy_dataset):
    big = toy_dataset
    a = to_transitions(big, stride=3, offset="random", seed=5)
    b = to_transitions(big, stride=3, offset="random", seed=5)
    np.testing.assert_array_equal(a.timestep, b.timestep)
    np.testing.assert_array_equal(a.episode, b.episode)
    _check_true_successors(big, a)
    # Each episode keeps steps off, off + 3, ... for one per-episode offset in [0, 3).
    for i in range(len(big)):
        t = a.timestep[a.episode == i]
        if t.size:
            assert t[0] < 3 and (np.diff(t) == 3).all()
    offsets = set()
    for seed in range(20):
        tr = to_transitions(big, stride=3, offset="random", seed=seed)
        offsets.update((tr.timestep[tr.episode == 2] % 3).tolist())
    assert offsets == {0, 1, 2}
    rng = np.random.default_rng(1)
    np.testing.assert_array_equal(
        to_transitions(big, 3, "random", rng).timestep,
        to_transitions(big, 3, "random", np.random.default_rng(1)).timestep,
    )


def test_subsampling_errors(toy_dataset):
    with pytest.raises(DataError, match="stride must be >= 1, got 0"):
        to_transitions(toy_dataset, stride=0)
    with pytest.raises(DataError, match=r"offset must be an int in \[0, 3\) or 'random', got 3"):
        to_transitions(toy_dataset, stride=3, offset=3)
    with pytest.raises(DataError, match="offset='random' needs a seed"):
        to_transitions(toy_dataset, stride=3, offset="random")
    with pytest.raises(DataError, match="kept no transitions"):
        to_transitions(toy_dataset, stride=10, offset=6)


def test_select_masks_every_field_and_keeps_the_metadata(toy_dataset):
    from dataclasses import fields

    tr = to_transitions(toy_dataset)
    assert tr.env_id is None and to_transitions(toy_dataset).n_actions == 3
    named = to_transitions(
        type(toy_dataset)(toy_dataset.episodes, 3, env_id="CartPole-v1", metadata={})
    )
    assert named.env_id == "CartPole-v1"
    for mask in (np.arange(len(tr)) % 3 == 1, np.array([0, 2, 5])):
        sub = named.select(mask)
        for f in fields(named):
            v = getattr(named, f.name)
            if isinstance(v, np.ndarray):
                np.testing.assert_array_equal(getattr(sub, f.name), v[mask], err_msg=f.name)
        assert (sub.n_actions, sub.env_id) == (3, "CartPole-v1")


def test_subsample_is_to_transitions_with_the_same_arguments(toy_dataset):

    a = subsample(toy_dataset, 2, offset="random", seed=7)
    b = to_transitions(toy_dataset, stride=2, offset="random", seed=7)
    for x, y in ((a.timestep, b.timestep), (a.episode, b.episode)):
        np.testing.assert_array_equal(x, y)
    c = subsample(toy_dataset, 2, offset=1)
    np.testing.assert_array_equal(c.timestep, to_transitions(toy_dataset, 2, offset=1).timestep)
    assert not np.array_equal(c.timestep, subsample(toy_dataset, 2).timestep)
    with pytest.raises(DataError, match=r"^offset='random' needs a seed$"):
        subsample(toy_dataset, 2, offset="random")
