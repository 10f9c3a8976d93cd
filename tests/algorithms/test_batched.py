"""Many runs in one batched model: each equals the same run trained alone (float tolerance)."""

from __future__ import annotations

import numpy as np
import pytest

from ckil.algorithms import get_learner_class, make_learner
from ckil.data import Dataset, to_transitions

# Small budgets that still move every parameter; per-algorithm options merged over them.
SMALL: dict[str, dict[str, object]] = {
    "bc": {"steps": 40, "batch_size": 16},
    "rcal": {"steps": 40, "batch_size": 16},
    "iq_learn": {"steps": 40, "batch_size": 16, "lr": 1e-3},
    "avril": {"steps": 40, "batch_size": 16, "lr": 1e-3},
    "edm": {"steps": 20, "batch_size": 16, "buffer_size": 100, "sgld_steps": 3},
    # ValueDICE's ν gradients start near zero (orthogonal init, zero biases), where Adam's
    # g / (sqrt(v) + eps) turns float-rounding differences into visible ones within ~20
    # updates; 5 updates test the batching itself.
    "valuedice": {"steps": 5, "batch_size": 16, "actor_lr": 1e-3},
    "ckil": {"steps": 40, "batch_size": 16, "h1": 0.05},
    "ckil_minibatch": {"steps": 20, "batch_size": 16, "h1": 0.05, "mode": "minibatch"},
    # the default bandwidth_scale = 0: the held-out scale selection, its candidate fits of
    # all runs trained in one batched model, then the final fits
    "ckil_select": {"steps": 20, "batch_size": 16, "scale_grid": (1.0, 0.1, 0.01)},
}
NOT_BATCHED = {"ckil_tabular", "bc_tabular"}  # see their docstrings


def _datasets(demos: Dataset) -> list:
    """Three different data sets of equal size (different strides' offsets and seeds)."""
    return [to_transitions(demos, stride=2, offset="random", seed=s) for s in range(3)]


@pytest.mark.parametrize("key", sorted(SMALL))
def test_batched_equals_alone(key, cartpole_demos):
    name = "ckil" if key.startswith("ckil") else key
    data = _datasets(cartpole_demos)
    sizes = {len(d) for d in data}
    learner = make_learner(name, **SMALL[key])
    assert get_learner_class(name).batchable
    seeds = [5, 6, 7]
    together = learner.fit_many(data, seeds)
    probe = np.concatenate([d.states for d in data])
    for d, seed, res in zip(data, seeds, together):
        alone = make_learner(name, **{**SMALL[key], "seed": seed}).fit(d)
        # the networks' outputs (logits or Q-values: IQ-Learn's softmax(Q / 0.001) would
        # magnify float rounding a thousandfold)
        np.testing.assert_allclose(
            res.policy.scores(probe), alone.policy.scores(probe), rtol=1e-4, atol=1e-5
        )
        assert res.policy.config == alone.policy.config
        assert res.log.info.get("batched_runs") == 3 or len(sizes) > 1
        np.testing.assert_allclose(
            res.log.column("loss"), alone.log.column("loss"), rtol=1e-4, atol=1e-6
        )
        if key == "ckil_select":
            got, want = res.log.info["scale_selection"], alone.log.info["scale_selection"]
            assert got["chosen"] == want["chosen"]
            np.testing.assert_allclose(got["brier"], want["brier"], rtol=1e-5)


@pytest.mark.parametrize("weighting", ["sum", "mean", "normalized"])
def test_ckil_runs_of_different_sizes_batch_like_alone(weighting, cartpole_demos):
    """Exact-mode CKIL runs with 500, 336 and 250 balance points and batch_size 400: the first
    draws 400 points per update, the others use all of theirs, in one batched model."""
    data = [to_transitions(cartpole_demos, stride=s) for s in (4, 6, 8)]
    opts = {"steps": 15, "batch_size": 400, "h1": 0.05, "loss_weighting": weighting}
    seeds = [1, 2, 3]
    together = make_learner("ckil", **opts).fit_many(data, seeds)
    probe = data[0].states
    for d, seed, res in zip(data, seeds, together):
        alone = make_learner("ckil", **opts, seed=seed).fit(d)
        assert res.log.info["batched_runs"] == 3
        np.testing.assert_allclose(
            res.policy.scores(probe), alone.policy.scores(probe), rtol=1e-4, atol=1e-5
        )
        np.testing.assert_allclose(
            res.log.column("loss"), alone.log.column("loss"), rtol=1e-5, atol=1e-9
        )


def test_valuedice_runs_smaller_than_the_minibatch_batch_like_alone(cartpole_demos):
    """Three runs with 250, 167 and 125 transitions and a minibatch of 200: the first draws
    200 rows per update, the others all of theirs (a ragged, masked batch), in one batched
    model; each run's terms and policy equal the run trained alone."""
    data = [to_transitions(cartpole_demos, stride=s) for s in (4, 6, 8)]
    sizes = [len(d) + int(d.terminated.sum()) for d in data]
    assert sizes[0] > 200 > sizes[1] > sizes[2]
    opts = {"steps": 5, "batch_size": 200, "actor_lr": 1e-3, "log_every": 1}
    seeds = [1, 2, 3]
    together = make_learner("valuedice", **opts).fit_many(data, seeds)
    probe = data[0].states
    for d, seed, res in zip(data, seeds, together):
        alone = make_learner("valuedice", **opts, seed=seed).fit(d)
        assert res.log.info["batched_runs"] == 3
        for term in ("J", "grad_penalty", "orth_reg"):
            assert len(res.log.column(term)) == 5
            np.testing.assert_allclose(
                res.log.column(term), alone.log.column(term), rtol=1e-5, atol=2e-6
            )
        np.testing.assert_allclose(
            res.policy.scores(probe), alone.policy.scores(probe), rtol=1e-4, atol=1e-5
        )


def test_every_algorithm_is_batched_or_says_why():
    from ckil.algorithms import available_algorithms

    for name in available_algorithms():
        assert get_learner_class(name).batchable == (name not in NOT_BATCHED), name


def test_unbatched_fit_many_is_sequential_fits(cartpole_demos):
    data = [to_transitions(cartpole_demos, stride=s) for s in (1, 3)]
    many = make_learner("ckil_tabular", bins=4, steps=20).fit_many(data, [0, 1])
    s, _ = cartpole_demos.all_states_actions()
    for seed, d, res in zip([0, 1], data, many):
        alone = make_learner("ckil_tabular", bins=4, steps=20, seed=seed).fit(d)
        assert "batched_runs" not in res.log.info
        np.testing.assert_array_equal(
            res.policy.action_probabilities(s), alone.policy.action_probabilities(s)
        )
    assert not np.array_equal(  # the two fits are of their own data
        many[0].policy.action_probabilities(s), many[1].policy.action_probabilities(s)
    )


def test_fit_many_defaults_and_errors(cartpole_demos):
    from ckil.errors import ConfigError

    learner = make_learner("bc", steps=3, seed=2)
    res = learner.fit_many([cartpole_demos, cartpole_demos])
    assert [r.policy.config["seed"] for r in res] == [2, 3]
    with pytest.raises(ConfigError, match="2 datasets but 1 seeds"):
        learner.fit_many([cartpole_demos, cartpole_demos], [0])
