"""Where the expert pools come from, and the per-repeat draw of tau episodes.

A pool is ``size`` episodes of an expert on one environment. When the module
``ckil.experts.pools`` exists (the shipped RL-Zoo pools), :func:`get_pool` asks its
``get_pool(env_id, expert=..., n_episodes=..., seed=..., cache_dir=..., progress=...)``
for every pool with ``epsilon == 0``, and for ``epsilon > 0`` too if that function takes an
``epsilon`` argument. Otherwise, and for experts that module does not know (it raises
:class:`~ckil.errors.CkilError`), the pool is collected here with
:func:`ckil.experts.collect` (``heuristic``, ``sb3:PATH``, ``policy:PATH``) and cached as
``<cache_dir>/bench-pools/<env>-<expert>-n<size>-s<seed>-e<epsilon>.npz``.

The cache directory is ``$CKIL_CACHE_DIR`` if set, else ``~/.cache/ckil``. Files are written
to a temporary name and renamed, so concurrent workers building the same pool are harmless.
"""

from __future__ import annotations

import importlib
import inspect
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ckil.data import Dataset, load_dataset, save_dataset
from ckil.errors import CkilError

__all__ = ["cache_dir", "draw_episodes", "get_pool", "pool_source"]

_MEMO: dict[tuple[Any, ...], Dataset] = {}


def cache_dir(override: str | Path | None = None) -> Path:
    if override is not None:
        return Path(override)
    env = os.environ.get("CKIL_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "ckil"


def _pools_module() -> Any:
    try:
        return importlib.import_module("ckil.experts.pools")
    except ImportError:
        return None


def pool_source(expert: str, epsilon: float) -> str:
    """``"ckil.experts.pools"`` or ``"collect"``: which code builds this pool."""
    mod = _pools_module()
    if mod is None or not hasattr(mod, "get_pool"):
        return "collect"
    if epsilon > 0 and "epsilon" not in inspect.signature(mod.get_pool).parameters:
        return "collect"
    return "ckil.experts.pools"


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s)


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
    ds = None
    if pool_source(expert, epsilon) == "ckil.experts.pools":
        kwargs: dict[str, Any] = dict(
            expert=expert, n_episodes=size, seed=seed, cache_dir=cache_dir(cache), progress=progress
        )
        if epsilon > 0:
            kwargs["epsilon"] = epsilon
        try:
            ds = _pools_module().get_pool(env_id, **kwargs)
        except CkilError:
            if expert == "zoo":
                raise
            ds = None  # an expert that module does not serve: collect it here
    if ds is None:
        if expert == "zoo":
            raise CkilError(
                "pool expert 'zoo' needs ckil.experts.pools, which this ckil does not have; "
                "use expert = 'heuristic' in the [pool] table"
            )
        path = (
            cache_dir(cache)
            / "bench-pools"
            / _safe(f"{env_id}-{expert}-n{size}-s{seed}-e{epsilon:g}.npz")
        )
        if path.exists():
            ds = load_dataset(path)
        else:
            from ckil.experts import collect

            ds = collect(env_id, expert, size, seed, epsilon=epsilon, progress=progress)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
            save_dataset(ds, tmp)
            os.replace(tmp, path)
    if len(ds.episodes) < size:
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
