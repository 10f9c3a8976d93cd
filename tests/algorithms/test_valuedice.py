"""ValueDICE (offline): the objective on a hand-made batch, absorbing states, learning on
CartPole, divergence, determinism, save/load and config checks."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from ckil.algorithms import make_learner
from ckil.algorithms.valuedice import orthogonal_regularization, valuedice_objective
from ckil.errors import DivergenceError
from ckil.experts import collect


def slow_j(nu_e, nu_next, nu_init, gamma):
    diffs = [e - gamma * nx for e, nx in zip(nu_e, nu_next)]
    n = len(diffs)
    return math.log(sum(math.exp(x) for x in diffs) / n) - (1 - gamma) * sum(nu_init) / n


def test_valuedice_objective_matches_slow_formula():
    nu_e = [0.5, -1.0, 2.0, 0.1]
    nu_next = [0.2, 0.3, -0.4, 1.0]
    nu_init = [1.0, 0.0, -2.0, 0.5]
    j = valuedice_objective(
        torch.tensor(nu_e), torch.tensor(nu_next), torch.tensor(nu_init), 0.9
    ).item()
    assert j == pytest.approx(slow_j(nu_e, nu_next, nu_init, 0.9), rel=1e-6)


def test_valuedice_objective_of_two_runs_is_each_runs_own():
    """``(R, B)`` inputs: run r's J from row r alone (no batch mean mixes the runs)."""
    nu_e = [[0.5, -1.0, 2.0, 0.1], [1.5, 0.0, -0.5, 0.3]]
    nu_next = [[0.2, 0.3, -0.4, 1.0], [-1.0, 0.8, 0.1, 0.0]]
    nu_init = [[1.0, 0.0, -2.0, 0.5], [3.0, 2.0, 4.0, 1.0]]
    j = valuedice_objective(torch.tensor(nu_e), torch.tensor(nu_next), torch.tensor(nu_init), 0.8)
    assert j.shape == (2,)
    for r in range(2):
        want = slow_j(nu_e[r], nu_next[r], nu_init[r], 0.8)
        assert j[r].item() == pytest.approx(want, rel=1e-6)


def test_orthogonal_regularization_matches_slow_formula():
    torch.manual_seed(0)
    layers = [nn.Linear(3, 4), nn.Linear(4, 2)]
    got = orthogonal_regularization([layer.weight for layer in layers], 1e-4).item()
    slow = 0.0
    for layer in layers:
        w = layer.weight.detach().numpy()
        for i in range(w.shape[0]):
            for k in range(w.shape[0]):
                if i != k:
                    slow += float(np.dot(w[i], w[k])) ** 2
    assert got == pytest.approx(1e-4 * slow, rel=1e-5)


@pytest.fixture(scope="module")
def cartpole():
    return collect("CartPole-v1", "heuristic", 3, seed=0)


def test_valuedice_adds_absorbing_transitions_for_true_terminals():
    ds = collect("Acrobot-v1", "heuristic", 2, seed=0)
    n_term = sum(ep.terminated for ep in ds.episodes)
    assert n_term > 0
    fit = make_learner("valuedice", steps=5, grad_penalty_mode="none").fit(ds)
    assert fit.log.info["absorbing_transitions"] == n_term
    # CartPole's heuristic episodes end by the time limit: no absorbing state.
    cp = collect("CartPole-v1", "heuristic", 1, seed=0)
    assert make_learner("valuedice", steps=5).fit(cp).log.info["absorbing_transitions"] == 0


def test_valuedice_divergence_is_reported(cartpole):
    with pytest.raises(DivergenceError, match="term '"):
        make_learner("valuedice", steps=50, nu_lr=1e25).fit(cartpole)


def test_the_sample_set_holds_one_absorbing_row_per_terminal():
    """The rows ValueDICE trains on (through the update contract's state): every expert
    transition, then one absorbing -> absorbing row per true terminal, marked as such."""
    from ckil.algorithms.engine import Runs
    from ckil.data import to_transitions

    ds = collect("Acrobot-v1", "heuristic", 2, seed=0)
    tr = to_transitions(ds)
    n_term = int(tr.terminated.sum())
    assert n_term == 2
    learner = make_learner("valuedice", steps=5)
    state = learner.init_state([tr], learner.config, Runs((0,)))
    assert state.data.sizes == (len(tr) + n_term,)
    live = state.data.tensors["live"][0, :, 0]
    assert live[: len(tr)].eq(1).all() and live[len(tr) :].eq(0).all()
    live2 = state.data.tensors["live2"][0, :, 0]
    assert int((live2 == 0).sum()) == 2 * n_term  # the terminals' s' and the absorbing rows' own


@pytest.mark.parametrize(
    ("options", "penalised"),
    [
        ({}, True),
        ({"grad_penalty": 1.0}, True),
        ({"grad_penalty": 0.0}, False),
        ({"grad_penalty_mode": "none"}, False),
    ],
)
def test_one_update_logs_its_terms_under_their_names(cartpole, options, penalised):
    """One update returns J (finite), the gradient penalty (>= 0) exactly when its mode is
    ``interpolate`` with a positive coefficient, and the actor's orthogonal regulariser,
    which equals the slow formula on the weights before the step."""
    from ckil.algorithms.engine import Runs
    from ckil.data import to_transitions

    learner = make_learner("valuedice", batch_size=8, **options)
    cfg, runs = learner.config, Runs((0,))
    state = learner.init_state([to_transitions(cartpole)], cfg, runs)
    stage = next(iter(learner.stages(state, cfg)))
    with torch.no_grad():
        orth = orthogonal_regularization(state.actor.weights[:-1], cfg.orth_reg).item()
    terms = stage.update(state, stage.data.sample(runs.rngs, 8), 0)
    assert set(terms) == {"J", "orth_reg"} | ({"grad_penalty"} if penalised else set())
    assert torch.isfinite(terms["J"]).all()
    assert not penalised or (terms["grad_penalty"] >= 0).all()
    assert terms["orth_reg"].item() == pytest.approx(orth, rel=1e-6)


@pytest.mark.parametrize(
    "options",
    [{}, {"grad_penalty_mode": "none"}, {"gumbel_hard": False}, {"normalize_obs": False}],
)
def test_one_backward_pass_gives_the_two_players_their_separate_gradients(
    cartpole, options, monkeypatch
):
    """The update's single backward pass (the actor's actions through reverse_grad) gives
    bitwise the gradients of the two separate passes it replaced: ν's of J + penalty and the
    actor's of -J + orthogonal regularisation, on the same minibatch and noise, 2 runs."""
    import ckil.algorithms.valuedice as vd
    from ckil.algorithms.engine import Runs
    from ckil.data import to_transitions

    learner = make_learner("valuedice", batch_size=16, **options)
    cfg = learner.config
    data = [to_transitions(cartpole), to_transitions(cartpole, stride=2)]

    def fresh():
        runs = Runs((3, 4))
        state = learner.init_state(data, cfg, runs)
        return state, state.data.sample(runs.rngs, 16)

    state, batch = fresh()
    learner.update(state, batch, 0)
    got = [p.grad.clone() for p in state.nu.parameters() + state.actor.parameters()]

    monkeypatch.setattr(vd, "reverse_grad", lambda x: x)  # the plain game, two passes
    state, batch = fresh()
    terms, nu_loss, orth = learner.objective(state, batch)
    nu_params, actor_params = state.nu.parameters(), state.actor.parameters()
    want = list(torch.autograd.grad(nu_loss.sum(), nu_params, retain_graph=True))
    want += torch.autograd.grad((-terms["J"] + orth).sum(), actor_params)

    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert torch.equal(g, w)
    assert any(float(w.abs().max()) > 0 for w in want[len(nu_params) :])  # the actor moves
