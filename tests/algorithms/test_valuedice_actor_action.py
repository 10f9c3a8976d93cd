"""ValueDICE: the actor's action reaches ν in the same form as the expert's (issue: the
soft Gumbel-softmax sample let ν tell them apart by how peaked the vector is)."""

import numpy as np
import torch

from ckil.algorithms import make_learner
from ckil.algorithms.valuedice import actor_action_vector


def test_hard_sample_is_an_exact_one_hot_with_a_gradient():
    torch.manual_seed(0)
    logits = torch.randn(64, 3, requires_grad=True)
    a = actor_action_vector(logits, 1.0, hard=True)
    assert torch.equal(a.detach().sum(1), torch.ones(64))
    assert set(a.detach().unique().tolist()) == {0.0, 1.0}
    (a * torch.arange(3.0)).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0


def test_soft_sample_is_not_one_hot():
    torch.manual_seed(0)
    a = actor_action_vector(torch.zeros(64, 3), 1.0, hard=False)
    assert (a.max(1).values < 1.0 - 1e-3).any()


def test_straight_through_is_the_default():
    assert make_learner("valuedice").config.gumbel_hard is True


def test_sample_by_hand_with_given_draws():
    """softmax((logits + g) / T) with g = -log E, E from ``exponential`` (asked for the shape
    without the run axis, returning one draw per run); hard: the one-hot of its argmax, as
    wide as the action set although the last action is never drawn."""
    logits = torch.tensor(
        [[[3.0, 0.0, -9.0], [0.0, 2.0, -9.0]], [[1.0, 1.5, -9.0], [2.0, 0.0, -9.0]]]
    )
    e = torch.tensor([[[0.5, 1.5, 1.0], [2.0, 0.7, 1.2]], [[1.1, 0.6, 0.9], [0.8, 1.9, 1.3]]])
    asked = []

    def exponential(shape):
        asked.append(tuple(shape))
        return e

    soft = actor_action_vector(logits, 0.5, False, exponential)
    z = (logits.numpy() - np.log(e.numpy())) / 0.5
    want = np.exp(z - z.max(-1, keepdims=True))
    want /= want.sum(-1, keepdims=True)
    np.testing.assert_allclose(soft.numpy(), want, rtol=1e-5)
    hard = actor_action_vector(logits, 0.5, True, exponential)
    assert asked == [(2, 3), (2, 3)]
    np.testing.assert_allclose(hard.numpy(), np.eye(3)[want.argmax(-1)], atol=1e-6)
    assert want.argmax(-1).tolist() == [[0, 1], [1, 0]]  # both runs, both actions drawn


def test_default_draw_is_torchs_gumbel_softmax_at_the_temperature():
    """Without ``exponential`` the noise is torch's global generator's, drawn as
    ``F.gumbel_softmax(logits, tau=temperature)`` draws it: the same sample as the formula
    given those draws, at a temperature other than 1."""
    logits = torch.randn(1, 5, 3, generator=torch.Generator().manual_seed(1))
    for hard in (False, True):
        torch.manual_seed(7)
        got = actor_action_vector(logits, 0.5, hard)
        torch.manual_seed(7)
        want = actor_action_vector(
            logits, 0.5, hard, lambda shape: torch.empty(1, *shape).exponential_()
        )
        torch.testing.assert_close(got, want)
