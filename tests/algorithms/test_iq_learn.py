"""IQ-Learn (offline, chi-squared): loss against a slow formula, learning, divergence."""

import math

import numpy as np
import pytest
import torch

from ckil.algorithms import get_learner_class, make_learner
from ckil.algorithms.iq_learn import iq_learn_loss
from ckil.cli import main
from ckil.data import save_dataset
from ckil.errors import DivergenceError
from ckil.experts import collect
from ckil.policies import load_policy

from .two_runs import first_batch_of_two_runs, scale_run_zero


@pytest.fixture(scope="module")
def cartpole():
    return collect("CartPole-v1", "heuristic", 3, seed=0)


def slow_iq_loss(q, qn, a, d, alpha, gamma, chi2_alpha):
    """The same loss with Python floats and loops, written from the paper's equations."""

    def V(row):
        return alpha * math.log(sum(math.exp(x / alpha) for x in row))

    n = len(a)
    r = [q[i][a[i]] - gamma * (1 - d[i]) * V(qn[i]) for i in range(n)]
    softq = -sum(r) / n
    value = sum(V(q[i]) - gamma * (1 - d[i]) * V(qn[i]) for i in range(n)) / n
    chi2 = sum(x * x for x in r) / n / (4 * chi2_alpha)
    return softq + value + chi2, softq, value, chi2


def _t(q, qn, a, d):
    return (
        torch.tensor(q, dtype=torch.float64),
        torch.tensor(qn, dtype=torch.float64),
        torch.tensor(a),
        torch.tensor(d, dtype=torch.float64),
    )


def test_loss_by_hand():
    # Q(s) = Q(s') = (0, 0), alpha 1, gamma 0.5: V = log 2, r = -0.5 log 2,
    # softq = 0.5 log 2, value = log 2 - 0.5 log 2, chi2 = (0.5 log 2)^2 / 2.
    out = iq_learn_loss(*_t([[0.0, 0.0]], [[0.0, 0.0]], [0], [0.0]), alpha=1.0, gamma=0.5)
    l2 = math.log(2)
    assert out["softq_loss"].item() == pytest.approx(0.5 * l2)
    assert out["value_loss"].item() == pytest.approx(0.5 * l2)
    assert out["chi2_loss"].item() == pytest.approx(0.125 * l2 * l2)
    assert out["loss"].item() == pytest.approx(l2 + 0.125 * l2 * l2)


@pytest.mark.parametrize("alpha", [0.5, 0.01])
def test_loss_matches_slow_formula(alpha):
    scale = 1.0 if alpha == 0.5 else 0.02  # keep exp(q / alpha) finite in Python floats
    q = (np.array([[0.3, -0.2, 0.1], [1.0, 0.5, -0.7], [-0.4, 0.2, 0.9]]) * scale).tolist()
    qn = (np.array([[0.1, 0.0, -0.3], [0.6, -0.1, 0.2], [2.0, 1.0, 0.0]]) * scale).tolist()
    a, d = [2, 0, 1], [0.0, 0.0, 1.0]
    out = iq_learn_loss(*_t(q, qn, a, d), alpha=alpha, gamma=0.9, chi2_alpha=0.5)
    want = slow_iq_loss(q, qn, a, d, alpha, 0.9, 0.5)
    got = [out[k].item() for k in ("loss", "softq_loss", "value_loss", "chi2_loss")]
    assert got == pytest.approx(want, rel=1e-9, abs=1e-12)
    # The first two terms are alpha * cross-entropy of softmax(Q / alpha).
    ce = torch.nn.functional.cross_entropy(torch.tensor(q) / alpha, torch.tensor(a)).item()
    assert got[1] + got[2] == pytest.approx(alpha * ce, rel=1e-6)


def test_absurd_learning_rate_is_reported_as_critic_divergence(cartpole):
    with pytest.raises(DivergenceError, match="critic"):
        make_learner("iq_learn", lr=1e4, steps=100).fit(cartpole)


def test_critic_limit_is_checked_while_finite(cartpole):
    with pytest.raises(DivergenceError, match=r"critic max\|Q\|"):
        make_learner("iq_learn", steps=200, lr=1e-2, max_abs_q=1e-6).fit(cartpole)


def test_presets_name_no_environment():
    # Per-environment settings (temperature, update counts) live in the benchmark profiles.
    assert set(get_learner_class("iq_learn").presets) == {"paper"}
    assert make_learner("iq_learn", preset="paper").config.normalize_obs is False


def test_cli_train(cartpole, tmp_path, capsys):
    data = save_dataset(cartpole, tmp_path / "d.npz")
    out = tmp_path / "p.safetensors"
    args = ["train", "--algo", "iq_learn", "--data", str(data), "--out", str(out)]
    assert main([*args, "--steps", "30", "--alpha", "0.01", "--no-progress"]) == 0
    assert load_policy(out).config["alpha"] == 0.01
    assert main([*args, "--alpha", "0", "--no-progress"]) == 2
    assert "alpha" in capsys.readouterr().err


def test_one_update_returns_the_loss_of_its_batch_per_run(cartpole):
    """Two runs (different networks) in one state, non-default alpha, gamma and chi2_alpha:
    ``update`` returns each run's slow-formula terms on its batch, and the largest |Q| over
    s and s' of that run alone."""
    learner = make_learner("iq_learn", batch_size=8, alpha=0.5, gamma=0.9, chi2_alpha=2.0)
    _, state, stage, batch = first_batch_of_two_runs(learner, cartpole, 8)
    scale_run_zero(state.net)  # run 0's Q an order of magnitude above run 1's
    with torch.no_grad():
        q, qn = state.net(batch["s"]).tolist(), state.net(batch["s2"]).tolist()
    terms = stage.update(state, batch, 0)
    for r in range(2):
        a, d = batch["a"][r].tolist(), batch["d"][r].tolist()
        want = slow_iq_loss(q[r], qn[r], a, d, 0.5, 0.9, 2.0)
        got = [terms[k][r].item() for k in ("loss", "softq_loss", "value_loss", "chi2_loss")]
        assert got == pytest.approx(want, rel=1e-5, abs=1e-7)
        assert terms["reward"][r].item() == pytest.approx(-want[1], rel=1e-5, abs=1e-7)
        big = max(abs(x) for row in q[r] + qn[r] for x in row)
        assert terms["q_max"][r].item() == pytest.approx(big, rel=1e-6)
    assert terms["q_max"][0].item() > 5 * terms["q_max"][1].item()
