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
    # the same checks run when the learner class is built directly
    cls = get_learner_class(name)
    with pytest.raises(ConfigError):
        cls(**{bounded[0].name: -1})
    with pytest.raises(ConfigError, match="unknown option"):
        cls(no_such_option=1)
    with pytest.raises(ConfigError, match="unknown preset"):
        make_learner(name, preset="no-such-preset")


@pytest.mark.parametrize("name", ALGOS)
def test_every_declared_bound_and_choice_is_enforced(name):
    """Exactly at and just past each declared bound, and outside each set of choices."""
    checked = 0
    for f in dataclasses.fields(get_learner_class(name).Config):
        m, kind = f.metadata, type(f.default)
        if kind not in (int, float) or isinstance(f.default, bool):
            kind = None
        if kind is not None and m.get("low") is not None:
            lo = kind(m["low"])
            bad = lo if m.get("low_open") else (lo - 1 if kind is int else lo - 1e-9)
            with pytest.raises(ConfigError, match=f"option '{f.name}' must be >"):
                make_learner(name, **{f.name: bad})
            checked += 1
        if kind is not None and m.get("high") is not None:
            hi = kind(m["high"])
            with pytest.raises(ConfigError, match=f"option '{f.name}' must be <="):
                make_learner(name, **{f.name: hi + 1 if kind is int else hi + 1e-9})
            checked += 1
        if m.get("choices"):
            with pytest.raises(ConfigError, match=f"option '{f.name}' must be one of"):
                make_learner(name, **{f.name: "no-such-choice"})
            checked += 1
    assert checked >= 2


def test_fit_does_not_reassign_the_config(tiny):
    learner = make_learner("bc", **small_overrides("bc"))
    cfg = learner.config
    learner.fit(tiny)
    assert learner.config is cfg


@pytest.mark.parametrize("name", ALGOS)
def test_fit_leaves_config_and_data_unchanged(name, tiny):
    """scikit-learn's rule: fit neither reassigns nor mutates the config, nor writes into the
    caller's arrays (also checked for a Transitions input)."""
    import copy

    learner = make_learner(name, **small_overrides(name))
    cfg = learner.config
    cfg_dict = copy.deepcopy(config_to_dict(cfg))
    before = [
        (ep.observations.copy(), ep.actions.copy(), ep.terminated, ep.truncated)
        for ep in tiny.episodes
    ]
    learner.fit(tiny)
    assert config_to_dict(learner.config) == cfg_dict
    for ep, (o, a, te, tr) in zip(tiny.episodes, before):
        np.testing.assert_array_equal(ep.observations, o)
        np.testing.assert_array_equal(ep.actions, a)
        assert (ep.terminated, ep.truncated) == (te, tr)
    tr = to_transitions(tiny)
    arrays = {
        f.name: getattr(tr, f.name).copy()
        for f in dataclasses.fields(tr)
        if isinstance(getattr(tr, f.name), np.ndarray)
    }
    assert arrays, "Transitions holds no arrays?"
    learner.fit(tr)
    for k, v in arrays.items():
        np.testing.assert_array_equal(getattr(tr, k), v, err_msg=k)
    assert config_to_dict(learner.config) == cfg_dict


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


# ------------------------------------------------------------------------------ learning
# Every learner must learn a task on which an untrained (or wrong) learner fails.
#
# Continuous learners: Acrobot-v1 from 3 demonstrations of the shipped A2C expert (a tanh MLP:
# its action depends non-linearly on the state), and every demonstration ends in `terminated`
# (the goal was reached), so the learners that bootstrap through s' see true terminal
# states. Score: mean return over 10 evaluation episodes (seeds 10000..10009); expert -83.4,
# uniformly random -500.
#
# Measured 2026-12-13 on the learners as they were before the training engine (issue 11)
# rewrote them (main 8699bec; load ~15 on 2 cores, 1 torch thread), same data and evaluation;
# after the rewrite (e9a8377) the trained cases were rerun on all seeds: all pass, and DSFN
# seed 2 still fails (the one-update numbers were not remeasured then):
# * after ONE update, every learner scores -500 on seeds 0, 1 and 2, except CKIL at seed 1
#   (-425.7): all 24 (learner, seed) pairs miss the pass mark of -200;
# * with the budgets below (seeds 0, 1, 2): bc -82.0/-87.5/-81.0, ckil -80.7/-84.7/-81.4,
#   rcal -82.0/-86.1/-81.0, iq_learn -78.1/-82.5/-73.7, avril -78.5/-78.9/-81.5,
#   edm -78.6/-80.3/-79.6, valuedice -82.0/-166.2/-83.7, dsfn -111.4/-86.3/-500.0.
# The pass mark -200 sits between the two. Seed 0 runs in the default suite, seeds 1 and 2
# with -m slow. DSFN at seed 2 is a strict xfail (it must keep failing until DSFN is fixed,
# and then the mark must go). Why (measured 2026-12-13, main c5130b5, load ~8; script and
# numbers in docs/testing.md): neither the pass mark nor a too-small budget explains it.
# * It is not the threshold: the score is -500, the floor (the goal is never reached).
# * DSFN at this budget is a coin flip across seeds: seeds 0..5 give -111.4, -86.3, -500.0,
#   -500.0, -443.1, -89.8. Its returned DQN policy agrees with the expert's action on 37-87%
#   of the training states, and the max-margin loop hardly closes in (margin 1.61 -> 1.59
#   at seed 2; the uniform policy's own distance to mu_E is 1.6-1.9).
# * More budget does not make seed 2 reliable: 2000 successor-feature and 3000 DQN steps per
#   round (2 rounds) give -147.8, but DSFN's default budget (5 rounds, ~32,000 updates)
#   gives -500.0 again (margin 1.84 -> 1.26, agreement 58%).
# * The cause is the method on expert-only data, not a bug found in the code: the batch DQN
#   of step 5 sees only the expert's action in each state, so its greedy choice between that
#   action and the others rests on Q-values no transition ever trained, and the outcome
#   depends on the initialisation. The seed-0 case passes, but only as weak evidence.
# The budgets are test budgets, not defaults: IQ-Learn's, AVRIL's and ValueDICE's actor
# learning rates are raised to 1e-3 so that ~1000 updates suffice.
ACROBOT_PASS = -200.0
LEARN_OVERRIDES: dict[str, dict[str, object]] = {
    "bc": {"steps": 500},
    "ckil": {"steps": 200},
    "rcal": {"steps": 500},
    "iq_learn": {"steps": 1000, "lr": 1e-3},
    "avril": {"steps": 1000, "lr": 1e-3},
    "edm": {"steps": 500, "sgld_steps": 10},
    "valuedice": {"steps": 1000, "actor_lr": 1e-3},
    "dsfn": {"rounds": 2, "pretrain_steps": 1000, "sf_steps": 300, "dqn_steps": 500},
}
# Tabular learners: MountainCar-v0 (the paper's 15 x 15 grid) from 10 demonstrations of the
# epsilon = 0.05 heuristic expert, all ending in `terminated`. Measured: ckil_tabular -141.0
# and bc_tabular -141.0 (500 steps), while the untrained uniform table (argmax = action 0
# everywhere) scores -200.0, as does a uniformly random policy. Pass mark -180. The fit is
# deterministic, so one seed says everything.
MOUNTAINCAR_PASS = -180.0
TABULAR = ("ckil_tabular", "bc_tabular")


def test_every_learner_has_a_learning_test():
    assert set(ALGOS) == set(LEARN_OVERRIDES) | set(TABULAR)


@pytest.fixture(scope="module")
def acrobot() -> Dataset:
    from ckil.experts import collect

    data = collect("Acrobot-v1", "zoo", 3, seed=0)
    assert all(ep.terminated and not ep.truncated for ep in data)
    return data


KNOWN_FAILURES = {
    ("dsfn", 2): (
        "measured -500.0: DSFN's batch DQN never sees a non-expert action; across seeds 0..5 "
        "half the fits fail (see the comment above)"
    )
}
LEARN_CASES = [
    pytest.param(
        name,
        seed,
        marks=[
            *([pytest.mark.slow] if seed else []),
            *(
                [pytest.mark.xfail(strict=True, reason=KNOWN_FAILURES[(name, seed)])]
                if (name, seed) in KNOWN_FAILURES
                else []
            ),
        ],
        id=f"{name}-{seed}",
    )
    for name in sorted(LEARN_OVERRIDES)
    for seed in (0, 1, 2)
]


@pytest.mark.parametrize(("name", "seed"), LEARN_CASES)
def test_learns_a_nonlinear_expert_with_terminal_states(name, seed, acrobot):
    from ckil.evaluation import evaluate

    pol = make_learner(name, seed=seed, **LEARN_OVERRIDES[name]).fit(acrobot).policy
    ret = evaluate(pol, "Acrobot-v1", 10).mean
    assert ret > ACROBOT_PASS, f"{name} seed {seed}: mean return {ret:.1f}"


@pytest.mark.parametrize("name", TABULAR)
def test_tabular_learns_mountaincar(name):
    from ckil.evaluation import evaluate
    from ckil.experts import collect
    from ckil.policies import TabularPolicy

    data = collect("MountainCar-v0", "heuristic", 10, seed=0, epsilon=0.05)
    assert all(ep.terminated for ep in data)
    pol = make_learner(name, grid="mountaincar").fit(data).policy
    assert evaluate(pol, "MountainCar-v0", 10).mean > MOUNTAINCAR_PASS
    untrained = TabularPolicy(np.full_like(pol.table, 1 / 3), pol.discretizer)
    assert evaluate(untrained, "MountainCar-v0", 10).mean <= MOUNTAINCAR_PASS


# ----------------------------------------------------------------------- terminal states
# A true terminal state has no future: nothing a learner computes may depend on the state it
# ended in, while the state a time-limit end stopped at is an ordinary state to bootstrap
# through. So, with the same arrays: moving the final observation of every episode leaves the
# fit exactly unchanged when the episodes end in `terminated`, and changes it for the learners
# that bootstrap through s' when they end in `truncated`.
# DSFN's feature pre-training predicts s' from (s, a), by design also at a terminal step; its
# next-state loss is switched off here (mse_weight = 0) so that only its TD targets read s'.
# The tabular learners' "data" grid spans every observed state, the final one included (a
# choice of the grid, not of the estimator); they run on the paper's fixed MountainCar grid.
TERMINAL_OVERRIDES: dict[str, dict[str, object]] = {"dsfn": {"mse_weight": 0.0}}
GRID_FROM_ALL_STATES = {"ckil_tabular", "bc_tabular"}
BOOTSTRAPS = {"iq_learn", "rcal", "dsfn", "valuedice"}


def _with_final_states_moved(data: Dataset, terminated: bool, moved: bool) -> Dataset:
    eps = []
    for ep in data.episodes:
        obs = ep.observations.copy()
        if moved:
            obs[-1] = obs[0]  # a state of the data: bounding boxes and statistics keep their range
        eps.append(Episode(obs, ep.actions, ep.rewards, terminated, not terminated))
    return Dataset(tuple(eps), data.n_actions, env_id=data.env_id)


@pytest.mark.parametrize("name", [a for a in ALGOS if a not in GRID_FROM_ALL_STATES])
def test_the_state_after_a_terminal_step_is_never_used(name, tiny, probe):
    kw = small_overrides(name, **TERMINAL_OVERRIDES.get(name, {}))

    def probs(terminated, moved):
        data = _with_final_states_moved(tiny, terminated, moved)
        return make_learner(name, **kw).fit(data).policy.action_probabilities(probe)

    np.testing.assert_array_equal(probs(True, True), probs(True, False))
    if name in BOOTSTRAPS:  # the control: the same move after a time-limit end does matter
        assert not np.array_equal(probs(False, True), probs(False, False))


# ---------------------------------------------------------------------------- one update
def _trainables(state: object) -> list:
    """Every parameter and gradient-tracked tensor the state holds (one level deep)."""
    import torch

    out = []
    for v in vars(state).values():
        if callable(getattr(v, "parameters", None)) and not isinstance(v, torch.optim.Optimizer):
            out += [p for p in v.parameters() if isinstance(p, torch.Tensor)]
        elif isinstance(v, torch.Tensor) and v.requires_grad:
            out.append(v)
    return out


@pytest.mark.parametrize("name", ALGOS)
def test_one_update_can_be_called_alone(name, tiny):
    """The update contract (docs/adding_an_algorithm.md): a state built for one run, the first
    stage's batch, one call of update: finite (R,) loss terms, the trainable parameters move,
    and the same seed and batch give the same terms."""
    import torch

    from ckil.algorithms.engine import Runs

    learner = make_learner(name, **small_overrides(name))
    cfg, data = learner.config, to_transitions(tiny)

    def one_update():
        runs = Runs((0,))
        state = learner.init_state([data], cfg, runs)
        stage = next(iter(learner.stages(state, cfg)))
        batch = None if stage.data is None else stage.data.sample(runs.rngs, stage.batch_size)
        before = [p.detach().clone() for p in _trainables(state)]
        terms = stage.update(state, batch, 0)
        return before, _trainables(state), terms

    before, after, terms = one_update()
    assert terms, "update returned no loss term"
    for k, v in terms.items():
        assert v.shape == (1,) and torch.isfinite(v).all(), k
    assert before, "the state holds no trainable tensor"
    assert any(not torch.equal(b, a) for b, a in zip(before, after)), "nothing was updated"
    _, _, again = one_update()
    for k in terms:
        assert torch.equal(terms[k].detach(), again[k].detach()), k
