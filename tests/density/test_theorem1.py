"""Theorem 1, empirically: P-hat and T-hat converge at fixed points as n grows.

Synthetic MDP with closed-form densities: s ~ N(0, 1), pi(a=1 | s) = sigmoid(2 s),
s' = 0.8 s + 0.3 (2a - 1) + 0.3 eps, a' ~ pi(. | s'). Bandwidths shrink as (A3) allows:
h = 0.3 n^(-1/3) -> 0 and n^(-1/2) |H|^(-1/2) = n^(-1/2) h^(-1/2) -> 0.
The same construction makes docs/theorem1.png (tests/density/theorem1_figure.py).
"""

import numpy as np

from ckil.density import ConditionalKDE

SIGMA = 0.3


def policy(s):
    return 1.0 / (1.0 + np.exp(-2.0 * s))


def sample(n, rng):
    s = rng.normal(size=n)
    a = (rng.random(n) < policy(s)).astype(int)
    s2 = 0.8 * s + 0.3 * (2 * a - 1) + SIGMA * rng.normal(size=n)
    a2 = (rng.random(n) < policy(s2)).astype(int)
    return s[:, None], a, s2[:, None], a2


def true_T(s, a, s2):
    mu = 0.8 * s + 0.3 * (2 * a - 1)
    return np.exp(-0.5 * ((s2 - mu) / SIGMA) ** 2) / (SIGMA * np.sqrt(2 * np.pi))


def true_P(s, a, s2, a2):
    p1 = policy(s2)
    return np.where(a2 == 1, p1, 1 - p1) * true_T(s, a, s2)


QUERIES = np.array(
    [
        (s, a, 0.8 * s + 0.3 * (2 * a - 1) + d, b)
        for s in (-1.0, 0.0, 1.0)
        for a in (0, 1)
        for d in (-0.2, 0.0, 0.2)
        for b in (0, 1)
    ]
)


def errors(n, reps=3, seed=0):
    qs, qa, qs2, qa2 = (
        QUERIES[:, :1],
        QUERIES[:, 1].astype(int),
        QUERIES[:, 2:3],
        QUERIES[:, 3].astype(int),
    )
    eT, eP = [], []
    for r in range(reps):
        s, a, s2, a2 = sample(n, np.random.default_rng([seed, n, r]))
        h = 0.3 * n ** (-1.0 / 3.0)
        kde = ConditionalKDE(h, h3=h, action_kernel="indicator").fit(s, a, s2, a2, 2)
        eT.append(
            np.mean(np.abs(kde.transition_density(qs, qa, qs2) - true_T(qs[:, 0], qa, qs2[:, 0])))
        )
        eP.append(
            np.mean(
                np.abs(kde.joint_density(qs, qa, qs2, qa2) - true_P(qs[:, 0], qa, qs2[:, 0], qa2))
            )
        )
    return float(np.mean(eT)), float(np.mean(eP))


def test_errors_fall_as_n_grows():
    res = {n: errors(n) for n in (100, 1000, 10000)}
    for k in (0, 1):  # T-hat, then P-hat
        e = [res[n][k] for n in (100, 1000, 10000)]
        assert e[0] > e[1] > e[2], e
        assert e[2] < 0.6 * e[0], e
