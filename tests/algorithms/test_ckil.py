"""CKIL learner: refusals, diagnostics, presets and learning."""

import logging

import numpy as np
import pytest

from ckil.algorithms import make_learner
from ckil.algorithms.ckil import _TorchStats, balance_loss
from ckil.data import Dataset, Episode, to_transitions
from ckil.density.bandwidth import paper_h1
from ckil.errors import CkilError, ConfigError, DataError
from ckil.experts import collect


@pytest.fixture(scope="module")
def cartpole():
    return collect("CartPole-v1", "heuristic", 1, seed=0)


def test_refuses_data_without_quadruples():
    eps = tuple(Episode(np.zeros((2, 3)) + i, np.array([i % 2])) for i in range(4))
    with pytest.raises(DataError, match=r"no \(s, a, s', a'\) tuple"):
        make_learner("ckil", steps=5).fit(Dataset(eps, 2))


@pytest.mark.parametrize("h1", [0.0, -0.1, float("nan")])
def test_refuses_non_positive_bandwidth(h1):
    with pytest.raises(ConfigError, match="h1"):
        make_learner("ckil", h1=h1)


def test_paper_bandwidth_needs_its_table_value():
    ds = collect("MountainCar-v0", "heuristic", 1, seed=0)
    with pytest.raises(ConfigError, match="paper"):
        make_learner("ckil", bandwidth="paper", steps=5).fit(ds)


def test_zero_variance_dimension_is_handled(cartpole, caplog):
    eps = []
    for ep in cartpole.episodes:
        obs = np.concatenate([ep.observations, np.full((len(ep.observations), 1), 3.0)], axis=1)
        eps.append(Episode(obs, ep.actions, ep.rewards, ep.terminated, ep.truncated))
    ds = Dataset(tuple(eps), 2)
    with caplog.at_level(logging.WARNING, logger="ckil"):
        fit = make_learner("ckil", steps=20, h1=0.01).fit(ds)
    assert "zero variance" in caplog.text
    assert np.all(np.isfinite(fit.policy.action_probabilities(ds[0].observations)))


def test_non_finite_statistics_name_the_cause(cartpole):
    with pytest.raises(CkilError, match="not finite"):
        make_learner("ckil", h1=1e-300, backend="dense", steps=5, standardize=False).fit(cartpole)


def test_pi_star_range_is_logged_before_training(cartpole, caplog):
    with caplog.at_level(logging.INFO, logger="ckil"):
        fit = make_learner("ckil", steps=5, h1=0.01).fit(cartpole)
    ps = fit.log.info["pi_star"]
    assert 0.0 <= ps["min"] <= ps["median"] <= ps["max"] <= 1.0 + 1e-9
    assert "per-point optimum A/B" in caplog.text


def _separated_episode(seed=0):
    """One episode through the 25 points of a 5 x 5 grid spaced 1 apart (in a random order,
    random actions): at h1 = 0.01 (kernel std 0.1) every point's only kernel neighbour is
    itself."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0)), -1).reshape(-1, 2) - 2.0
    obs = g[rng.permutation(25)]
    return Dataset((Episode(obs, rng.integers(2, size=24), None, False, True),), 2)


def test_paper_bandwidth_is_table_1(cartpole):
    with pytest.raises(ConfigError, match="bandwidth 'paper' is the paper's Table 1 value"):
        make_learner("ckil", preset="paper", steps=1).fit(cartpole)
    h1 = paper_h1("CartPole-v1", 1)  # the profiles pass it (override table paper_table1_h1)
    fit = make_learner("ckil", preset="paper", mode="exact", steps=1, h1=h1).fit(cartpole)
    assert fit.log.info["bandwidth"]["h1"] == 0.01  # Table 1, CartPole, tau = 1
    assert fit.log.info["h3"] == pytest.approx(0.01 ** (5 / 4))  # h1^((m+1)/m), m = 4


@pytest.mark.parametrize("mode", ["exact", "minibatch"])
def test_literal_reading_learns_the_algebras_pi_star(mode):
    """The notes' diagnostic: with the action as a Gaussian coordinate and the constants kept,
    P-hat / T-hat at an isolated data point is exactly (2 pi)^(-1/2) = 0.3989, below 1/2, and
    the paper's Algorithm 1 (minibatch CKDE, eq. (6)'s sums) drives pi(a'_j | s'_j) there."""
    data = _separated_episode()
    fit = make_learner("ckil", preset="paper", mode=mode, h1=0.01, steps=300).fit(data)
    assert fit.log.info["mode"] == mode
    ps = fit.log.info["pi_star"]
    for k in ("min", "median", "max"):
        assert ps[k] == pytest.approx(1 / np.sqrt(2 * np.pi), rel=1e-6)
    q = to_transitions(data).quadruples()
    pi = fit.policy.action_probabilities(q.next_states)[np.arange(len(q)), q.next_actions]
    # exact mode converges at every point; minibatch CKDE (batches of 64 drawn with
    # replacement from 23 tuples) is noisier, but its typical point sits there too.
    off = np.abs(pi - 1 / np.sqrt(2 * np.pi))
    assert (off.max() if mode == "exact" else np.median(off)) < 0.05, pi
    assert np.all(pi < 0.6)


def _stats(state_index, actions, A, B, C):
    """One run's balance statistics from lists: point j at state ``state_index[j]`` with
    action ``actions[j]`` and float64 A, B, C."""
    import torch

    def f64(x):
        return torch.tensor(x, dtype=torch.float64)

    return _TorchStats(torch.tensor(state_index), torch.tensor(actions), f64(A), f64(B), f64(C))


@pytest.mark.parametrize("weighting", ["sum", "mean", "normalized"])
def test_balance_loss_by_hand(weighting):
    import torch

    probs = torch.tensor([[0.25, 0.75], [0.5, 0.5]], dtype=torch.float64)
    # B on both sides of 1 (normalized divides by it), one B = 0 point
    stats = _stats([0, 0, 1], [0, 1, 1], A=[0.2, 0.3, 0.0], B=[2.0, 0.5, 0.0], C=[0.1, 0.5, 0.3])
    # quad_j = B pi^2 - 2 A pi + C, pi = 0.25, 0.75, 0.5
    quad = [2.0 * 0.0625 - 0.1 + 0.1, 0.5 * 0.5625 - 0.45 + 0.5, 0.3]
    plogp = [0.25 * np.log(0.25) + 0.75 * np.log(0.75), np.log(0.5)]  # both negative
    want_bal = {
        "sum": sum(quad),
        "mean": sum(quad) / (3 * 5),  # n_j = 3 balance points, n_cond = 5
        "normalized": (quad[0] / 2.0 + quad[1] / 0.5 + 0.0) / 3,  # B = 0: weight 0
    }[weighting]
    want_ent = 0.1 * (sum(plogp) if weighting == "sum" else np.mean(plogp))
    bal, ent = balance_loss(probs, stats, weighting, 0.1, 5)
    assert bal.item() == pytest.approx(want_bal, rel=1e-12)
    assert ent.item() == pytest.approx(want_ent, rel=1e-12)
    assert ent.item() < 0  # lam * sum p log p: minimising it raises the entropy


# lam large enough for the entropy term to dominate each weighting's balance term on this data
# (measured: the balance term is ~6e5 with sum, ~1.3 with mean, ~0.01 with normalized).
ENTROPY_DOMINATES = {"sum": 1e7, "mean": 100.0, "normalized": 1.0}


@pytest.mark.parametrize("weighting", ["sum", "mean", "normalized"])
def test_entropy_term_pulls_towards_uniform(cartpole, weighting):
    """Large lam gives a near-uniform policy, lam = 0 a confident one (a flipped sign in the
    entropy term would make large lam give the most confident policy of all)."""
    x = cartpole[0].observations

    def entropy(lam):
        fit = make_learner(
            "ckil", loss_weighting=weighting, lam=lam, steps=100, h1=0.01, batch_size=0
        ).fit(cartpole)
        p = fit.policy.action_probabilities(x)
        return float(-(p * np.log(np.clip(p, 1e-30, 1))).sum(1).mean())

    if weighting == "normalized":  # the data do not make any policy near-uniform
        assert entropy(0.0) < 0.2
    assert entropy(ENTROPY_DOMINATES[weighting]) > 0.6  # ln 2 = 0.693 is uniform


def test_subsampled_transitions_and_neighbors_backend(cartpole):
    data = to_transitions(cartpole, stride=5)
    dense = make_learner("ckil", steps=30, h1=0.01, backend="dense").fit(data)
    sparse = make_learner("ckil", steps=30, h1=0.01, backend="neighbors").fit(data)
    x = cartpole[0].observations
    np.testing.assert_allclose(
        dense.policy.action_probabilities(x), sparse.policy.action_probabilities(x), atol=1e-4
    )


@pytest.mark.parametrize("weighting", ["sum", "mean", "normalized"])
def test_balance_loss_of_padded_runs_equals_each_run_alone(weighting):
    """Two runs on a run axis, the second padded (a zero-statistics point, a state row of
    weight 0): each run's terms are its own."""
    import torch

    g = torch.Generator().manual_seed(0)
    probs = torch.softmax(torch.randn(2, 3, 2, generator=g, dtype=torch.float64), -1)
    one = _stats([0, 1, 2], [1, 0, 1], A=[0.2, 0.6, 0.1], B=[1.0, 2.0, 0.5], C=[0.1, 0.5, 0.3])
    two = _stats([0, 1], [0, 0], A=[0.3, 0.4], B=[1.5, 1.0], C=[0.2, 0.2])  # 2 points, 2 states
    both = _TorchStats(
        state_index=torch.tensor([[0, 1, 2], [0, 1, 0]]),
        actions=torch.tensor([[1, 0, 1], [0, 0, 0]]),
        A=torch.stack([one.A, torch.cat([two.A, torch.zeros(1, dtype=torch.float64)])]),
        B=torch.stack([one.B, torch.cat([two.B, torch.zeros(1, dtype=torch.float64)])]),
        C=torch.stack([one.C, torch.cat([two.C, torch.zeros(1, dtype=torch.float64)])]),
        n_points=torch.tensor([3.0, 2.0], dtype=torch.float64),
        state_weight=torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]], dtype=torch.float64),
    )
    n_cond = torch.tensor([5.0, 4.0], dtype=torch.float64)
    bal, ent = balance_loss(probs, both, weighting, 0.1, n_cond)
    for r, (stats, states) in enumerate([(one, 3), (two, 2)]):
        b1, e1 = balance_loss(probs[r, :states], stats, weighting, 0.1, float(n_cond[r]))
        assert bal[r].item() == pytest.approx(b1.item(), rel=1e-12)
        assert ent[r].item() == pytest.approx(e1.item(), rel=1e-12)


@pytest.mark.parametrize("weighting", ["sum", "mean", "normalized"])
def test_one_update_returns_each_runs_objective_before_its_step(cartpole, weighting):
    """Two runs on different data (exact mode, every balance point in each update): the
    update returns, per run, the objective of that run's network before the step on that
    run's own statistics, ``loss = balance + entropy_term``, under the names CKIL-tabular
    logs too (``test_ckil_tabular_update_terms_by_hand``)."""
    import torch

    from ckil.algorithms.engine import Runs

    learner = make_learner("ckil", h1=0.3, batch_size=0, lam=0.2, loss_weighting=weighting)
    runs = Runs((0, 1))
    data = [to_transitions(cartpole, stride=5), to_transitions(cartpole, stride=7)]
    state = learner.init_state(data, learner.config, runs)
    stage = next(iter(learner.stages(state, learner.config)))
    pts = state.points
    with torch.no_grad():
        probs = torch.softmax(state.net(pts.states), -1).double().numpy()
    before = [p.detach().clone() for p in state.net.parameters()]
    terms = stage.update(state, None, 0)
    assert set(terms) == {"loss", "balance", "entropy_term"}
    assert pts.n[0] != pts.n[1]  # the second run is padded
    for r in range(2):
        n, n_s = pts.n[r], int(pts.full.state_weight[r].sum())
        si, a = pts.state_index[r, :n].numpy(), pts.actions[r, :n].numpy()
        A, B, C = (pts.abc[r, :n, k].numpy() for k in range(3))
        pi = probs[r, si, a]
        quad = B * pi**2 - 2 * A * pi + C
        n_cond = float(pts.n_cond[r])
        bal = {
            "sum": quad.sum(),
            "mean": quad.sum() / (n * n_cond),
            "normalized": np.mean(np.where(B > 0, quad / np.where(B > 0, B, 1.0), 0.0)),
        }[weighting]
        plogp = (probs[r, :n_s] * np.log(probs[r, :n_s])).sum(-1)
        ent = 0.2 * (plogp.sum() if weighting == "sum" else plogp.mean())
        assert terms["balance"][r].item() == pytest.approx(bal, rel=1e-9)
        assert terms["entropy_term"][r].item() == pytest.approx(ent, rel=1e-9)
        assert terms["loss"][r].item() == pytest.approx(bal + ent, rel=1e-12)
    after = list(state.net.parameters())
    assert all(not torch.equal(b[r], p[r]) for b, p in zip(before, after) for r in range(2))
