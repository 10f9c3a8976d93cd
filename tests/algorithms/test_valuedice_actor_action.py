"""ValueDICE: the actor's action reaches ν in the same form as the expert's (issue: the
soft Gumbel-softmax sample let ν tell them apart by how peaked the vector is)."""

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
