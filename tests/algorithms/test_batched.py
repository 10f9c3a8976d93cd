"""Many runs in one batched model: each equals the same run trained alone (float tolerance)."""

from __future__ import annotations

import numpy as np
import pytest

from ckil.algorithms import get_learner_class, make_learner
from ckil.data import Dataset, to_transitions

# Small budgets that still move every parameter; per-algorithm options merged over them.
SMALL: dict[str, dict[str, object]] = {
    "bc": {"steps": 40, "batch_size": 16},
}


def _datasets(demos: Dataset) -> list:
    """Three different data sets of equal size (different strides' offsets and seeds)."""
    return [to_transitions(demos, stride=2, offset="random", seed=s) for s in range(3)]


@pytest.mark.parametrize("name", sorted(SMALL))
def test_batched_equals_alone(name, cartpole_demos):
    data = _datasets(cartpole_demos)
    sizes = {len(d) for d in data}
    learner = make_learner(name, **SMALL[name])
    assert get_learner_class(name).batchable
    seeds = [5, 6, 7]
    together = learner.fit_many(data, seeds)
    probe = np.concatenate([d.states for d in data])
    for d, seed, res in zip(data, seeds, together):
        alone = make_learner(name, **{**SMALL[name], "seed": seed}).fit(d)
        np.testing.assert_allclose(
            res.policy.action_probabilities(probe),
            alone.policy.action_probabilities(probe),
            rtol=1e-4,
            atol=1e-5,
        )
        assert res.policy.config == alone.policy.config
        assert res.log.info.get("batched_runs") == 3 or len(sizes) > 1
        np.testing.assert_allclose(
            res.log.column("loss"), alone.log.column("loss"), rtol=1e-4, atol=1e-6
        )


def test_fit_many_defaults_and_errors(cartpole_demos):
    from ckil.errors import ConfigError

    learner = make_learner("bc", steps=3, seed=2)
    res = learner.fit_many([cartpole_demos, cartpole_demos])
    assert [r.policy.config["seed"] for r in res] == [2, 3]
    with pytest.raises(ConfigError, match="2 datasets but 1 seeds"):
        learner.fit_many([cartpole_demos, cartpole_demos], [0])
