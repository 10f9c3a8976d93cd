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

from .two_runs import first_batch_of_two_runs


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


def test_one_update_replayed_by_hand_per_run(cartpole):
    """One update of two runs, replayed from the module docstring with copies of the runs'
    generators and network: each run draws ``batch_size`` buffer slots, re-initialises each
    with probability ``reinit_prob`` from Uniform(-scale, scale)^d, runs ``sgld_steps`` SGLD
    steps from there, writes the samples back to those slots (and nowhere else), and the
    returned terms are the loss's on the expert batch and the samples, with the largest
    |logsumexp f| and |x| of that run alone."""
    import copy

    import numpy as np

    opts = {"batch_size": 8, "buffer_size": 500, "sgld_steps": 2, "reinit_prob": 0.5}
    learner = make_learner("edm", **opts, sgld_step=0.3, sgld_noise=0.05, sgld_init_scale=2.0)
    runs, state, stage, batch = first_batch_of_two_runs(learner, cartpole, 8)
    rngs = copy.deepcopy(runs.rngs)
    gens = [torch.Generator().set_state(g.get_state()) for g in runs.generators]
    net = copy.deepcopy(state.net)
    buf = state.buffer.clone()
    slots, starts, fresh_total = [], [], 0
    for r, rng in enumerate(rngs):
        sl = rng.integers(0, 500, size=8)
        start = buf[r, torch.as_tensor(sl)].clone()
        fresh = rng.random(8) < 0.5
        fresh_total += int(fresh.sum())
        new = rng.uniform(-2.0, 2.0, (int(fresh.sum()), 4))
        start[torch.as_tensor(fresh)] = torch.as_tensor(new, dtype=torch.float32)
        slots.append(sl)
        starts.append(start)
    x = torch.stack(starts)
    for _ in range(2):
        x.requires_grad_(True)
        (g,) = torch.autograd.grad(torch.logsumexp(net(x), dim=-1).sum(), x)
        eps = torch.stack([torch.randn(8, 4, generator=gen) for gen in gens])
        x = (x + 0.3 * g + 0.05 * eps).detach()
    with torch.no_grad():
        fp, fq = net(batch["x"]), net(x)
    terms = stage.update(state, batch, 0)
    assert 0 < fresh_total < 16 and len(set(slots[0])) == len(set(slots[1])) == 8
    for r in range(2):
        want = slow_edm_loss(fp[r].tolist(), batch["a"][r].tolist(), fq[r].tolist())
        got = [terms[k][r].item() for k in ("loss", "loss_pi", "loss_rho")]
        assert got == pytest.approx(want, rel=1e-5, abs=1e-6)
        lse_p = torch.logsumexp(fp[r], -1)
        lse_q = torch.logsumexp(fq[r], -1)
        assert terms["energy_data"][r].item() == pytest.approx(-lse_p.mean().item(), rel=1e-5)
        assert terms["energy_sgld"][r].item() == pytest.approx(-lse_q.mean().item(), rel=1e-5)
        big = torch.cat([lse_p, lse_q]).abs().max().item()
        assert terms["energy_max"][r].item() == pytest.approx(big, rel=1e-5)
        assert terms["sgld_x_max"][r].item() == pytest.approx(x[r].abs().max().item(), rel=1e-6)
        kept = np.setdiff1d(np.arange(500), slots[r])
        torch.testing.assert_close(state.buffer[r, torch.as_tensor(slots[r])], x[r])
        assert torch.equal(state.buffer[r, torch.as_tensor(kept)], buf[r, torch.as_tensor(kept)])
