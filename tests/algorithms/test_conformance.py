"""The contract every registered algorithm must meet (picked up from the registry).

Each algorithm is fitted on a tiny dataset (two 40-step CartPole episodes) with a small number
of updates. A new algorithm that needs other small settings to run quickly adds them to
``CONFORMANCE_OVERRIDES``; one whose fit does not depend on the seed at all (a closed-form
estimator, say) lists itself in ``SEED_INDEPENDENT``, and the test then asserts that
different seeds give identical predictions instead.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ckil.algorithms import FitResult, available_algorithms, get_learner_class, make_learner
from ckil.algorithms.base import config_from_dict, config_to_dict
from ckil.data import Dataset, Episode, to_transitions
from ckil.errors import ConfigError
from ckil.policies import load_policy

# Per-algorithm options that keep the conformance fits small; merged over the step override.
CONFORMANCE_OVERRIDES: dict[str, dict[str, object]] = {
    "bc": {"batch_size": 16},
    # The conformance data are 4-D CartPole states: a coarse grid keeps the counts small.
    "ckil_tabular": {"bins": 4},
    "bc_tabular": {"bins": 4},
    "ckil": {"batch_size": 16},
    "dsfn": {"rounds": 1, "pretrain_steps": 30, "sf_steps": 20, "dqn_steps": 20},
}
# Algorithms whose fitted policy does not depend on the seed.
SEED_INDEPENDENT: set[str] = {"ckil_tabular", "bc_tabular"}
# Names of the "how long to train" option, whichever the algorithm uses.
STEP_FIELDS = ("steps", "n_steps", "iterations", "updates", "epochs")
SMALL_STEPS = 30

ALGOS = available_algorithms()


def small_overrides(name: str, **extra: object) -> dict[str, object]:
    fields = {f.name for f in dataclasses.fields(get_learner_class(name).Config)}
    out: dict[str, object] = {f: SMALL_STEPS for f in STEP_FIELDS if f in fields}
    out.update(CONFORMANCE_OVERRIDES.get(name, {}))
    out.update(extra)
    return out


@pytest.fixture(scope="module")
def tiny(cartpole_demos) -> Dataset:
    eps = tuple(
        Episode(ep.observations[:41], ep.actions[:40], ep.rewards[:40], False, True)
        for ep in cartpole_demos
    )
    return Dataset(eps, 2, env_id="CartPole-v1")


@pytest.fixture(scope="module")
def probe(tiny) -> np.ndarray:
    """Training states plus off-distribution states."""
    s, _ = tiny.all_states_actions()
    return np.concatenate([s, np.random.default_rng(0).normal(scale=0.3, size=(20, 4))])


_FITS: dict[tuple[str, int], FitResult] = {}


def fit(name: str, tiny: Dataset, seed: int) -> FitResult:
    key = (name, seed)
    if key not in _FITS:
        _FITS[key] = make_learner(name, **small_overrides(name, seed=seed)).fit(tiny)
    return _FITS[key]


@pytest.mark.parametrize("name", ALGOS)
def test_fit_and_predict(name, tiny, probe):
    res = fit(name, tiny, 0)
    assert isinstance(res, FitResult) and res.wall_time_s >= 0
    assert res.log.records, "the training log is empty"
    assert all(np.isfinite(v) for r in res.log.records for v in r.values())
    pol = res.policy
    assert pol.n_actions == 2 and pol.algo == get_learner_class(name).name
    a = pol.predict(probe)
    assert a.shape == (len(probe),) and a.dtype == np.int64 and ((a >= 0) & (a < 2)).all()
    one = pol.predict(probe[0])
    assert np.shape(one) == () and int(one) == a[0]
    p = pol.action_probabilities(probe)
    assert p.shape == (len(probe), 2) and np.isfinite(p).all() and (p >= 0).all()
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-6)
    s = pol.predict(probe, deterministic=False, rng=np.random.default_rng(0))
    assert s.shape == (len(probe),) and s.dtype == np.int64 and ((s >= 0) & (s < 2)).all()


@pytest.mark.parametrize("name", ALGOS)
def test_save_load_round_trip(name, tiny, probe, tmp_path):
    pol = fit(name, tiny, 0).policy
    back = load_policy(pol.save(tmp_path / f"{name}.safetensors"))
    np.testing.assert_array_equal(back.predict(probe), pol.predict(probe))
    np.testing.assert_array_equal(back.action_probabilities(probe), pol.action_probabilities(probe))
    assert back.algo == pol.algo and back.config == pol.config


@pytest.mark.parametrize("name", ALGOS)
def test_determinism(name, tiny, probe):
    import torch

    torch_state = torch.random.get_rng_state()
    np_state = np.random.get_state()  # noqa: NPY002 (checks that nobody seeds it)
    a = fit(name, tiny, 0).policy
    again = make_learner(name, **small_overrides(name, seed=0)).fit(tiny).policy
    np.testing.assert_array_equal(again.action_probabilities(probe), a.action_probabilities(probe))
    np.testing.assert_array_equal(again.predict(probe), a.predict(probe))
    # no global seeding: the global generators are untouched
    assert torch.equal(torch.random.get_rng_state(), torch_state)
    np_after = np.random.get_state()  # noqa: NPY002
    assert all(np.array_equal(x, y) for x, y in zip(np_after, np_state))
    other = fit(name, tiny, 1).policy
    same = np.array_equal(other.action_probabilities(probe), a.action_probabilities(probe))
    assert same == (name in SEED_INDEPENDENT)


@pytest.mark.parametrize("name", ALGOS)
def test_fit_accepts_transitions(name, tiny, probe):
    tr = to_transitions(tiny, stride=2)
    pol = make_learner(name, **small_overrides(name)).fit(tr).policy
    assert pol.predict(probe).shape == (len(probe),)


def _bounded_numeric_fields(name):
    for f in dataclasses.fields(get_learner_class(name).Config):
        low = f.metadata.get("low")
        if low is not None and low >= 0 and type(f.default) in (int, float):
            yield f


@pytest.mark.parametrize("name", ALGOS)
def test_bad_config_errors(name):
    bounded = list(_bounded_numeric_fields(name))
    assert bounded, f"{name} has no bounded numeric option"
    for f in bounded:
        with pytest.raises(ConfigError, match=f"option '{f.name}' must be >"):
            make_learner(name, **{f.name: -1})
    with pytest.raises(ConfigError, match="unknown option"):
        make_learner(name, no_such_option=1)
    f = bounded[0]
    with pytest.raises(ConfigError, match=f"option '{f.name}' must be"):
        make_learner(name, **{f.name: "ten"})
    # the same checks run in fit() for a learner built around a bad config
    cls = get_learner_class(name)
    learner = cls(**{bounded[0].name: -1})
    with pytest.raises(ConfigError):
        learner.fit(Dataset((Episode(np.zeros((3, 4)), [0, 1]),), 2))
    with pytest.raises(ConfigError, match="unknown preset"):
        make_learner(name, preset="no-such-preset")


@pytest.mark.parametrize("name", ALGOS)
def test_config_is_json_serialisable(name):
    cls = get_learner_class(name)
    cfg = make_learner(name).config
    d = json.loads(json.dumps(config_to_dict(cfg)))
    assert config_from_dict(cls.Config, d, name) == cfg
    for preset in cls.presets:
        make_learner(name, preset=preset)  # every preset is a valid config
    with pytest.raises(ConfigError, match="unknown option"):
        config_from_dict(cls.Config, {**d, "bogus": 1}, name)
