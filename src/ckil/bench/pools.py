"""The benchmark's expert pools, and the per-repeat draw of tau episodes.

A pool is ``size`` episodes of an expert on one environment. :func:`get_pool` is ckil's one
pool cache, :func:`ckil.experts.pools.get_pool` (keyed by the pool's full spec, checked on
load, rebuilt with a notice when corrupt or mismatched), with the ``[pool]`` table's
``epsilon`` passed as given, and an in-process memo so that a sweep builds or reads each
pool once.

The cache directory is ``$CKIL_CACHE_DIR`` if set, else ``~/.cache/ckil`` (pools live in its
``pools/`` folder).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ckil.data import Dataset
from ckil.errors import CkilError
from ckil.experts import pools as expert_pools

__all__ = ["cache_dir", "draw_episodes", "get_pool", "pool_source"]

_MEMO: dict[tuple[Any, ...], Dataset] = {}


def cache_dir(override: str | Path | None = None) -> Path:
    """The ckil cache root: ``override``, else ``$CKIL_CACHE_DIR``, else ``~/.cache/ckil``."""
    if override is not None:
        return Path(override)
    env = os.environ.get("CKIL_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "ckil"


def pool_source(
    env_id: str, expert: str, size: int, seed: int = 0, epsilon: float = 0.0, cache: Any = None
) -> str:
    """Where this pool is cached (the file :func:`get_pool` reads or writes)."""
    return str(expert_pools.pool_path(env_id, expert, size, seed, cache_dir(cache), epsilon))


def get_pool(
    env_id: str,
    expert: str,
    size: int,
    seed: int = 0,
    epsilon: float = 0.0,
    *,
    cache: str | Path | None = None,
    progress: bool = False,
) -> Dataset:
    """The pool of ``size`` expert episodes, built once and then read from the cache."""
    key = (env_id, expert, int(size), int(seed), float(epsilon), str(cache_dir(cache)))
    if key in _MEMO:
        return _MEMO[key]
    ds: Dataset = expert_pools.get_pool(
        env_id,
        expert=expert,
        n_episodes=size,
        seed=seed,
        cache_dir=cache_dir(cache),
        progress=progress,
        epsilon=float(epsilon),
    )
    if len(ds.episodes) < size:  # pragma: no cover - the cache checks the episode count
        raise CkilError(f"pool for {env_id} holds {len(ds.episodes)} episodes, fewer than {size}")
    _MEMO[key] = ds
    return ds


def draw_episodes(pool: Dataset, tau: int, seed: int) -> tuple[Dataset, list[int]]:
    """``tau`` distinct episodes drawn uniformly from ``pool`` with ``default_rng(seed)``;
    returns the sub-dataset and the pool indices (sorted, for the results row)."""
    n = len(pool.episodes)
    if tau > n:
        raise CkilError(f"cannot draw {tau} episodes from a pool of {n}")
    rng = np.random.default_rng(seed)
    idx = sorted(int(i) for i in rng.choice(n, size=tau, replace=False))
    sub = Dataset(
        tuple(pool.episodes[i] for i in idx),
        pool.n_actions,
        pool.obs_dim,
        pool.env_id,
        {**pool.metadata, "pool_indices": idx},
    )
    return sub, idx
