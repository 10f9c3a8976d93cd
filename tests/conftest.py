import os

os.environ.setdefault("CKIL_NO_PROGRESS", "1")
# One intra-op thread per test process: the networks are tiny, and under pytest-xdist (or a
# loaded machine) several threads per process only contend. Set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest


@pytest.fixture(scope="session")
def cartpole_demos():
    """Two short-ish CartPole episodes from the heuristic expert (shared, read-only)."""
    from ckil.experts import collect

    return collect("CartPole-v1", "heuristic", 2, seed=0)


@pytest.fixture
def toy_dataset():
    """Three hand-made episodes of a 2-D, 3-action problem: a terminal one, a truncated one
    and a terminal one, of lengths 4, 3 and 5."""
    from ckil.data import Dataset, Episode

    rng = np.random.default_rng(0)
    lengths = (4, 3, 5)
    ends = ((True, False), (False, True), (True, False))
    eps = tuple(
        Episode(rng.normal(size=(T + 1, 2)), rng.integers(0, 3, size=T), np.ones(T), te, tr)
        for T, (te, tr) in zip(lengths, ends)
    )
    return Dataset(eps, 3, env_id=None, metadata={"source": "toy"})
