"""EDM: loss against a slow formula, SGLD, learning, divergence of the energy."""

import math

import pytest
import torch

from ckil.algorithms import make_learner
from ckil.algorithms.edm import edm_loss, sgld
from ckil.cli import main
from ckil.data import save_dataset
from ckil.errors import DivergenceError
from ckil.experts import collect
from ckil.policies import load_policy


@pytest.fixture(scope="module")
def cartpole():
    return collect("CartPole-v1", "heuristic", 3, seed=0)


def lse(row):
    return math.log(sum(math.exp(x) for x in row))


def slow_edm_loss(fp, a, fq):
    ce = sum(lse(fp[i]) - fp[i][a[i]] for i in range(len(a))) / len(a)
    rho = sum(lse(r) for r in fq) / len(fq) - sum(lse(r) for r in fp) / len(fp)
    return ce + rho + rho * rho, ce, rho


def test_loss_by_hand():
    # f(s_p) = (0, 0), a = 0: CE = log 2; f(s_q) = (log 3, log 1): lse = log 4.
    # L_rho = log 4 - log 2 = log 2, so L = log 2 + log 2 + (log 2)^2.
    fp = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
    fq = torch.tensor([[math.log(3), 0.0]], dtype=torch.float64)
    out = edm_loss(fp, torch.tensor([0]), fq)
    l2 = math.log(2)
    assert out["loss_pi"].item() == pytest.approx(l2)
    assert out["loss_rho"].item() == pytest.approx(l2)
    assert out["loss"].item() == pytest.approx(2 * l2 + l2 * l2)
    assert out["energy_sgld"].item() == pytest.approx(-math.log(4))


def test_loss_matches_slow_formula():
    fp = [[0.3, -1.2, 0.5], [2.0, 0.1, -0.4]]
    fq = [[0.0, 0.2, 0.1], [-1.0, -2.0, 0.3], [1.5, 0.5, 0.7]]  # SGLD batch may differ in size
    a = [2, 0]
    out = edm_loss(
        torch.tensor(fp, dtype=torch.float64),
        torch.tensor(a),
        torch.tensor(fq, dtype=torch.float64),
    )
    got = [out[k].item() for k in ("loss", "loss_pi", "loss_rho")]
    assert got == pytest.approx(slow_edm_loss(fp, a, fq), rel=1e-9)


def test_sgld_is_gradient_ascent_on_logsumexp():
    # With a linear net f(x) = W x, grad_x logsumexp f = W^T softmax(W x); without noise one
    # step moves x by exactly step * that gradient.
    net = torch.nn.Linear(2, 2, bias=False)
    with torch.no_grad():
        net.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 2.0]]))
    x = torch.tensor([[0.5, -0.5]])
    p = torch.softmax(net(x), dim=1)
    want = x + 0.1 * p @ net.weight
    assert torch.allclose(sgld(net, x, 1, 0.1, 0.0), want)
    assert not sgld(net, x, 3, 0.1, 0.0).requires_grad


def test_absurd_learning_rate_is_reported(cartpole):
    with pytest.raises(DivergenceError, match=r"SGLD|energy"):
        make_learner("edm", lr=1e4, steps=100).fit(cartpole)


def test_energy_limit_is_checked_while_finite(cartpole):
    with pytest.raises(DivergenceError, match="energy"):
        make_learner("edm", steps=50, max_abs_energy=1e-3).fit(cartpole)


def test_defaults_are_the_reference_sgld_settings():
    c = make_learner("edm").config
    assert (c.buffer_size, c.sgld_steps, c.sgld_step, c.sgld_noise, c.reinit_prob) == (
        10_000,
        20,
        0.01,
        0.01,
        0.05,
    )


def test_cli_train(cartpole, tmp_path):
    data = save_dataset(cartpole, tmp_path / "d.npz")
    out = tmp_path / "p.safetensors"
    argv = ["train", "--algo", "edm", "--data", str(data), "--out", str(out), "--steps", "20"]
    assert main([*argv, "--sgld-steps", "3", "--no-progress"]) == 0
    assert load_policy(out).config["sgld_steps"] == 3
