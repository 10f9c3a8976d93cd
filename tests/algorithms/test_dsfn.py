"""DSFN: each loss and the max-margin QP against slow formulas, learning on CartPole,
divergence, determinism, save/load and config checks."""

import numpy as np
import pytest
import torch

from ckil.algorithms import make_learner
from ckil.algorithms.dsfn import (
    dqn_td_loss,
    expert_feature_expectation,
    max_margin_weights,
    successor_td_loss,
)
from ckil.errors import DivergenceError
from ckil.experts import collect

TINY = {"rounds": 2, "pretrain_steps": 40, "sf_steps": 20, "dqn_steps": 20}


def test_expert_feature_expectation_by_hand():
    # Two episodes: rows given out of order; episode 1 subsampled with stride 2.
    phi = np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 2.0], [1.0, 1.0], [3.0, 0.0]])
    episode = np.array([0, 0, 1, 1, 0])
    timestep = np.array([1, 0, 2, 0, 2])
    g = 0.5
    ep0 = phi[1] + g * phi[0] + g**2 * phi[4]
    ep1 = 2 * phi[3] + 2 * g**2 * phi[2]  # gaps 2, and the last gets the median gap 2
    want = (1 - g) * (ep0 + ep1) / 2
    np.testing.assert_allclose(expert_feature_expectation(phi, episode, timestep, g), want)


def test_successor_and_dqn_td_losses_match_slow_formulas():
    g = 0.9
    mu_sa = np.array([[1.0, 2.0], [0.5, -1.0]])
    phi_sa = np.array([[0.2, 0.4], [1.0, 0.0]])
    mu_next = np.array([[[1.0, 0.0], [0.0, 1.0]], [[2.0, 2.0], [-1.0, 3.0]]])
    pi_next = np.array([[0.25, 0.75], [1.0, 0.0]])
    done = np.array([0.0, 1.0])
    slow = 0.0
    for i in range(2):
        boot = sum(pi_next[i, b] * mu_next[i, b] for b in range(2))
        target = (1 - g) * phi_sa[i] + g * (1 - done[i]) * boot
        slow += ((mu_sa[i] - target) ** 2).sum()
    got = successor_td_loss(*(torch.tensor(x) for x in (mu_sa, phi_sa, mu_next, pi_next, done)), g)
    assert got.item() == pytest.approx(slow / 4)

    q_sa = np.array([1.0, -0.5])
    r = np.array([0.3, 0.1])
    q_next = np.array([[0.2, 0.8], [5.0, 1.0]])
    slow = ((1.0 - (0.3 + g * 0.8)) ** 2 + (-0.5 - 0.1) ** 2) / 2
    got = dqn_td_loss(*(torch.tensor(x) for x in (q_sa, r, q_next, done)), g)
    assert got.item() == pytest.approx(slow)


def test_td_losses_keep_a_leading_run_axis():
    """(R, B, ...) inputs give one loss per run, each the run's own (B, ...) loss."""
    gen = torch.Generator().manual_seed(0)

    def rnd(*shape):
        return torch.randn(*shape, generator=gen, dtype=torch.float64)

    R, B, K, p = 3, 5, 2, 4
    sf = (rnd(R, B, p), rnd(R, B, p), rnd(R, B, K, p), torch.rand(R, B, K, generator=gen))
    done = (torch.rand(R, B, generator=gen) < 0.4).double()
    got = successor_td_loss(*sf, done, 0.9)
    assert got.shape == (R,)
    for i in range(R):
        one = successor_td_loss(*(x[i] for x in sf), done[i], 0.9)
        assert got[i].item() == pytest.approx(one.item(), rel=1e-12)
    dq = (rnd(R, B), rnd(R, B), rnd(R, B, K))
    got = dqn_td_loss(*dq, done, 0.9)
    assert got.shape == (R,)
    for i in range(R):
        assert got[i].item() == pytest.approx(dqn_td_loss(*(x[i] for x in dq), done[i], 0.9).item())
    assert len(set(got.tolist())) == R


def test_max_margin_matches_brute_force_primal():
    rng = np.random.default_rng(0)
    mu_e = np.array([1.0, 2.0])
    mus = mu_e - np.array([[1.0, 0.2], [0.3, 1.0], [0.8, 0.9]]) + 0.01 * rng.normal(size=(3, 2))
    w, t, lam = max_margin_weights(mu_e, mus)
    theta = np.linspace(0, 2 * np.pi, 200_001)
    cand = np.stack([np.cos(theta), np.sin(theta)], 1)
    margins = (cand @ (mu_e - mus).T).min(axis=1)
    best = int(np.argmax(margins))
    # The grid's best is a lower bound, within its resolution of the optimum.
    assert margins[best] - 1e-9 <= t <= margins[best] + 1e-4
    assert np.linalg.norm(w) == pytest.approx(1.0)
    assert (w @ (mu_e - mus).T).min() == pytest.approx(t, abs=1e-7)  # w attains t
    np.testing.assert_allclose(w, cand[best], atol=1e-3)
    assert lam.sum() == pytest.approx(1.0) and (lam >= 0).all()
    # One policy: w points from μ_0 to μ_E.
    w1, t1, _ = max_margin_weights(mu_e, mu_e[None] - np.array([[3.0, 4.0]]))
    np.testing.assert_allclose(w1, [0.6, 0.8])
    assert t1 == pytest.approx(5.0)


@pytest.fixture(scope="module")
def cartpole():
    return collect("CartPole-v1", "heuristic", 3, seed=0)


def test_dsfn_divergence_is_reported(cartpole):
    with pytest.raises(DivergenceError, match="term '"):
        make_learner("dsfn", **{**TINY, "pretrain_lr": 1e25}).fit(cartpole)


def test_target_networks_are_copied_every_target_update_steps(cartpole):
    """Driving the stages by hand: in every TD stage (successor features and DQN) the target
    network equals the trained one right after updates target_update, 2 target_update, ...
    and keeps its previous weights after every other update."""
    from ckil.algorithms.engine import Runs
    from ckil.data import to_transitions

    learner = make_learner("dsfn", **{**TINY, "rounds": 1, "target_update": 3})
    cfg, runs = learner.config, Runs((0,))
    state = learner.init_state([to_transitions(cartpole)], cfg, runs)
    seen = []
    for stage in learner.stages(state, cfg):
        seen.append(stage.name)
        if stage.name == "features":
            continue
        td = state.td
        for step in range(7):
            old = [p.detach().clone() for p in td.target.parameters()]
            stage.update(state, stage.data.sample(runs.rngs, stage.batch_size), step)
            net, target = list(td.net.parameters()), list(td.target.parameters())
            copied = all(torch.equal(p, q) for p, q in zip(net, target, strict=True))
            kept = all(torch.equal(p, q) for p, q in zip(old, target, strict=True))
            assert (copied, kept) == (((step + 1) % 3 == 0), ((step + 1) % 3 != 0)), step
    assert seen == ["features", "successor_features_0", "dqn_1", "successor_features_1"]


def test_expert_feature_expectation_three_episodes_by_hand():
    """Three episodes: one whose first kept step is t = 3 (discounting starts there), one of
    a single kept step (weight 1), one of three; the mean is over episodes."""
    phi = np.array([[1.0, 0.0], [0.0, 2.0], [4.0, 1.0], [1.0, 1.0], [0.5, 3.0], [2.0, 0.0]])
    episode = np.array([2, 0, 0, 1, 2, 2])
    timestep = np.array([0, 3, 5, 7, 1, 2])
    g = 0.8
    ep0 = 2 * phi[1] + 2 * g**2 * phi[2]  # t = 3, 5: gap 2, the last gets the median gap 2
    ep1 = phi[3]  # one kept step at t = 7: weight 1, discount g^0
    ep2 = phi[0] + g * phi[4] + g**2 * phi[5]
    want = (1 - g) * (ep0 + ep1 + ep2) / 3
    np.testing.assert_allclose(expert_feature_expectation(phi, episode, timestep, g), want)


def test_max_margin_of_two_policies_by_hand():
    """mu_E - mu_1 = (1, 0), mu_E - mu_2 = (0, 2): the hull's minimum-norm point is
    lambda = (0.8, 0.2), v* = (0.8, 0.4), so t = sqrt(0.8) and w = v* / t."""
    mu_e = np.array([1.0, 2.0])
    w, t, lam = max_margin_weights(mu_e, mu_e - np.array([[1.0, 0.0], [0.0, 2.0]]))
    np.testing.assert_allclose(lam, [0.8, 0.2], atol=1e-6)
    assert t == pytest.approx(np.sqrt(0.8), rel=1e-9)
    np.testing.assert_allclose(w, np.array([0.8, 0.4]) / np.sqrt(0.8), atol=1e-6)
    # mu_E halfway between the two policies: it is in their hull, the margin is 0.
    _, t0, lam0 = max_margin_weights(mu_e, mu_e - np.array([[1.0, 1.0], [-1.0, -1.0]]))
    assert t0 == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(lam0, [0.5, 0.5], atol=1e-6)


def test_pretraining_update_returns_each_runs_batch_losses(cartpole):
    """One feature pre-training update of two runs (different data) returns, per run, the
    cross-entropy of its policy head and the MSE of its next-state head on its own batch
    (before the step), under their log names, computed from that run's networks alone."""
    import torch.nn.functional as F

    from ckil.algorithms.engine import Runs
    from ckil.data import to_transitions

    learner = make_learner("dsfn", **TINY)
    cfg, runs = learner.config, Runs((0, 1))
    data = [to_transitions(cartpole), to_transitions(cartpole, stride=2, offset=1)]
    state = learner.init_state(data, cfg, runs)
    stage = next(iter(learner.stages(state, cfg)))
    batch = stage.data.sample(runs.rngs, stage.batch_size)
    want = []
    with torch.no_grad():
        for r, d in enumerate(data):
            idx = batch["i"][r]
            assert int(idx.max()) < len(d)  # run r draws from its own rows only
            s = (
                torch.as_tensor(d.states, dtype=torch.float32)
                - torch.as_tensor(state.means[r], dtype=torch.float32)
            ) / torch.as_tensor(state.stds[r], dtype=torch.float32)
            s2 = (
                torch.as_tensor(d.next_states, dtype=torch.float32)
                - torch.as_tensor(state.means[r], dtype=torch.float32)
            ) / torch.as_tensor(state.stds[r], dtype=torch.float32)
            h = torch.tanh(state.feat.trunk.module(r)(s[idx]))
            ce = F.cross_entropy(
                state.feat.policy_head.module(r)(h), torch.as_tensor(d.actions)[idx]
            ).item()
            mse = ((state.feat.next_head.module(r)(h) - s2[idx]) ** 2).mean().item()
            want.append((ce, mse))
    terms = stage.update(state, batch, 0)
    assert set(terms) == {"pretrain_ce", "pretrain_mse"}
    assert terms["pretrain_ce"].shape == (2,)
    for r, (ce, mse) in enumerate(want):
        assert terms["pretrain_ce"][r].item() == pytest.approx(ce, rel=1e-5)
        assert terms["pretrain_mse"][r].item() == pytest.approx(mse, rel=1e-5)
    assert want[0] != pytest.approx(want[1])


def test_batched_runs_equal_alone_when_they_stop_at_different_rounds(cartpole_demos):
    """Three runs in one batched model, with a margin tolerance between their round-2 margins
    (measured from fits alone), so that one stops after one DQN policy while another goes on:
    each run's policy, rounds, feature distances and log equal its fit alone."""
    from ckil.data import to_transitions

    data = [to_transitions(cartpole_demos, stride=2, offset="random", seed=s) for s in range(3)]
    opts = {"rounds": 3, "pretrain_steps": 60, "sf_steps": 30, "dqn_steps": 30}
    seeds = [3, 4, 5]
    probe = np.concatenate([d.states for d in data])
    free = [make_learner("dsfn", **opts, seed=s).fit(d) for d, s in zip(data, seeds)]
    margins = sorted(f.log.info["rounds"][1]["margin"] for f in free)
    assert margins[0] < margins[-1]
    tol = (
        (margins[0] + margins[1]) / 2 if margins[0] < margins[1] else (margins[1] + margins[2]) / 2
    )
    opts["margin_tol"] = tol
    alone = [make_learner("dsfn", **opts, seed=s).fit(d) for d, s in zip(data, seeds)]
    n_pol = [a.log.info["n_policies"] for a in alone]
    assert 1 in n_pol and max(n_pol) > 1  # the runs do stop at different rounds
    together = make_learner("dsfn", **opts).fit_many(data, seeds)
    for res, one in zip(together, alone):
        assert res.log.info["batched_runs"] == 3
        for key in ("chosen_policy", "n_policies"):
            assert res.log.info[key] == one.log.info[key]
        assert [r["round"] for r in res.log.info["rounds"]] == [
            r["round"] for r in one.log.info["rounds"]
        ]
        np.testing.assert_allclose(
            [r["margin"] for r in res.log.info["rounds"]],
            [r["margin"] for r in one.log.info["rounds"]],
            rtol=1e-4,
        )
        np.testing.assert_allclose(
            res.log.info["feature_distance"], one.log.info["feature_distance"], rtol=1e-4
        )
        # the log holds exactly the stages the run trained alone
        assert [sorted(r) for r in res.log.records] == [sorted(r) for r in one.log.records]
        np.testing.assert_allclose(
            res.policy.scores(probe), one.policy.scores(probe), rtol=1e-4, atol=1e-5
        )


def test_max_margin_is_zero_when_mu_e_is_a_policy_s():
    mu_e = np.array([1.0, 2.0])
    w, t, lam = max_margin_weights(mu_e, mu_e[None])
    assert t == 0.0 and lam.tolist() == [1.0]
    assert w.shape == (2,) and w.dtype == np.float64 and not w.any()
