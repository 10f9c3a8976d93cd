"""End-to-end: collect -> train -> evaluate beats random on CartPole."""

from ckil.algorithms import make_learner
from ckil.evaluation import evaluate, random_return
from ckil.experts import collect


def test_bc_beats_random_on_cartpole():
    ds = collect("CartPole-v1", "heuristic", 2, seed=0)
    fit = make_learner("bc", steps=1500).fit(ds)
    learned = evaluate(fit.policy, "CartPole-v1", 10)
    rand = random_return("CartPole-v1", 10)
    assert learned.mean > rand.mean + 100
