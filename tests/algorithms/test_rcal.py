"""RCAL: loss against a slow formula, learning, divergence."""

import math

import pytest
import torch

from ckil.algorithms import make_learner
from ckil.algorithms.rcal import next_state_value, rcal_loss
from ckil.cli import main
from ckil.data import save_dataset
from ckil.errors import DivergenceError
from ckil.experts import collect
from ckil.policies import load_policy

from .two_runs import first_batch_of_two_runs, scale_run_zero


@pytest.fixture(scope="module")
def cartpole():
    return collect("CartPole-v1", "heuristic", 3, seed=0)


def rcal_next_value(row, kind):
    if kind == "logsumexp":
        return math.log(sum(math.exp(x) for x in row))
    z = sum(math.exp(x) for x in row)
    return sum(math.exp(x) / z * x for x in row)


def slow_rcal_loss(f, fn, a, d, gamma, lam, kind):
    def V(row):
        return rcal_next_value(row, kind)

    n = len(a)
    ce = sum(math.log(sum(math.exp(x) for x in f[i])) - f[i][a[i]] for i in range(n)) / n
    r = [f[i][a[i]] - gamma * (1 - d[i]) * V(fn[i]) for i in range(n)]
    sparsity = sum(abs(x) for x in r) / n
    return ce + lam * sparsity, ce, sparsity


def _t(f, fn, a, d):
    return (
        torch.tensor(f, dtype=torch.float64),
        torch.tensor(fn, dtype=torch.float64),
        torch.tensor(a),
        torch.tensor(d, dtype=torch.float64),
    )


def test_loss_by_hand():
    # f(s) = (1, 0), a = 0, f(s') = (0, 0), gamma 0.5, lambda 0.1:
    # CE = log(1 + e^-1); V(s') = log 2 (soft max) or 0 (softmax mean); R = 1 - 0.5 V.
    ce = math.log(1 + math.exp(-1))
    args = _t([[1.0, 0.0]], [[0.0, 0.0]], [0], [0.0])
    out = rcal_loss(*args, gamma=0.5, reward_reg=0.1)
    assert out["ce"].item() == pytest.approx(ce)
    assert out["loss"].item() == pytest.approx(ce + 0.1 * (1 - 0.5 * math.log(2)))
    out = rcal_loss(*args, gamma=0.5, reward_reg=0.1, next_value="softmax_mean")
    assert out["loss"].item() == pytest.approx(ce + 0.1 * 1.0)
    # A terminal s' contributes no value at all.
    out = rcal_loss(*_t([[1.0, 0.0]], [[9.0, 9.0]], [0], [1.0]), gamma=0.5, reward_reg=0.1)
    assert out["reward_abs"].item() == pytest.approx(1.0)


@pytest.mark.parametrize("kind", ["logsumexp", "softmax_mean"])
def test_loss_matches_slow_formula(kind):
    f = [[0.3, -1.2, 0.5], [2.0, 0.1, -0.4], [-0.5, 0.0, 0.5]]
    fn = [[1.0, 0.2, -0.1], [0.0, -2.0, 3.0], [0.4, 0.4, 0.4]]
    a, d = [1, 0, 2], [0.0, 1.0, 0.0]
    out = rcal_loss(*_t(f, fn, a, d), gamma=0.99, reward_reg=0.01, next_value=kind)
    got = [out[k].item() for k in ("loss", "ce", "reward_abs")]
    assert got == pytest.approx(slow_rcal_loss(f, fn, a, d, 0.99, 0.01, kind), rel=1e-9)


def test_absurd_learning_rate_is_reported(cartpole):
    with pytest.raises(DivergenceError, match="logits"):
        make_learner("rcal", lr=1e4, steps=100).fit(cartpole)


def test_cli_train(cartpole, tmp_path):
    data = save_dataset(cartpole, tmp_path / "d.npz")
    out = tmp_path / "p.safetensors"
    argv = ["train", "--algo", "rcal", "--data", str(data), "--out", str(out), "--steps", "20"]
    assert main([*argv, "--next-value", "softmax_mean", "--no-progress"]) == 0
    assert load_policy(out).config["next_value"] == "softmax_mean"


@pytest.mark.parametrize("kind", ["logsumexp", "softmax_mean"])
def test_one_update_returns_the_loss_of_its_batch_per_run(cartpole, kind):
    """Two runs (different networks) in one state: ``update`` returns, for
    each run, the slow formula's terms on that run's batch under the configured V(s'), and
    the largest |f| over s and s' of that run alone."""
    learner = make_learner("rcal", next_value=kind, batch_size=8, reward_reg=0.5, gamma=0.9)
    _, state, stage, batch = first_batch_of_two_runs(learner, cartpole, 8)
    scale_run_zero(state.net)  # run 0's logits an order of magnitude above run 1's
    with torch.no_grad():
        f, fn = state.net(batch["s"]).tolist(), state.net(batch["s2"]).tolist()
    terms = stage.update(state, batch, 0)
    for r in range(2):
        a, d = batch["a"][r].tolist(), batch["d"][r].tolist()
        want = slow_rcal_loss(f[r], fn[r], a, d, 0.9, 0.5, kind)
        got = [terms[k][r].item() for k in ("loss", "ce", "reward_abs")]
        assert got == pytest.approx(want, rel=1e-5)
        v = [rcal_next_value(row, kind) for row in fn[r]]
        mean_r = sum(f[r][i][a[i]] - 0.9 * (1 - d[i]) * v[i] for i in range(8)) / 8
        assert terms["reward"][r].item() == pytest.approx(mean_r, rel=1e-5, abs=1e-7)
        big = max(abs(x) for row in f[r] + fn[r] for x in row)
        assert terms["logits_max"][r].item() == pytest.approx(big, rel=1e-6)
    assert terms["logits_max"][0].item() > 5 * terms["logits_max"][1].item()


def test_next_state_value_by_hand():
    x = torch.tensor([[[0.0, math.log(3.0)]]], dtype=torch.float64)  # (R, B, A) = (1, 1, 2)
    assert next_state_value(x).item() == pytest.approx(math.log(4.0), rel=1e-12)
    assert next_state_value(x, "softmax_mean").item() == pytest.approx(0.75 * math.log(3.0))
    with pytest.raises(ValueError, match=r"^unknown next_value 'max'$"):
        next_state_value(x, "max")
