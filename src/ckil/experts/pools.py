"""The paper's pools of expert trajectories, built on demand and cached.

The paper draws its training sets from a pool of 1000 expert trajectories per environment.
:func:`get_pool` returns that pool as a :class:`~ckil.data.Dataset`: it loads it from the
cache if present, and otherwise collects it (vectorised, :func:`ckil.experts.collect`) and
writes it to the cache first.

* Determinism: episode ``i`` resets with seed ``seed + i`` and draws its epsilon
  perturbation from ``np.random.default_rng([seed, i])``, so a pool depends only on the
  environment, expert, ``n_episodes`` and ``seed`` (not on ``n_envs``), and a pool of
  ``n`` episodes is the first ``n`` episodes of any larger pool with the same seed.
* Experts: ``"zoo"`` (the default) is the shipped expert of :mod:`ckil.experts.zoo`, with
  its perturbation (epsilon 0.05 on MountainCar-v0, none elsewhere); any other name that
  :func:`ckil.experts.get_expert` accepts works too, unperturbed unless ``epsilon`` is given.
  Actions are the experts' deterministic (argmax) actions.
* Cache folder: ``<ckil cache>/pools``, where the ckil cache is ``cache_dir`` if given,
  else ``$CKIL_CACHE_DIR`` if set, else ``~/.cache/ckil`` (the same root ``ckil bench``
  uses for its own cache).
* Cache key: the file name holds the environment, the expert, epsilon, ``n_episodes``,
  ``seed`` and a digest of the expert: the bytes of the shipped or given model file, or the
  ckil version for built-in heuristics. A retrained shipped expert therefore never reuses
  a stale pool. Files are written atomically (temporary file, then rename).
"""

from __future__ import annotations

import hashlib
import os
import re
import time
from pathlib import Path
from typing import Any

from ckil.data.episodes import Dataset
from ckil.envs.registry import resolve_env_id
from ckil.errors import CkilError

__all__ = ["POOL_ENVS", "POOL_SIZE", "cache_root", "get_pool", "load_pool", "pool_path"]

POOL_ENVS = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3", "MountainCar-v0")
POOL_SIZE = 1000


def cache_root(cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """The folder pools are cached in: ``<cache_dir or $CKIL_CACHE_DIR or ~/.cache/ckil>/pools``."""
    if cache_dir is not None:
        root = Path(cache_dir)
    elif os.environ.get("CKIL_CACHE_DIR"):
        root = Path(os.environ["CKIL_CACHE_DIR"])
    else:
        root = Path.home() / ".cache" / "ckil"
    return root / "pools"


def _expert_digest(expert: str, env_id: str) -> str:
    from ckil import __version__

    h = hashlib.sha256()
    if expert == "zoo":
        from ckil.experts.zoo import _HEURISTIC, zoo_file

        if env_id in _HEURISTIC:
            h.update(f"heuristic {__version__}".encode())
        else:
            f = zoo_file(env_id)
            if not f.is_file():
                raise CkilError(f"the zoo expert for {env_id} is missing from the package")
            h.update(f.read_bytes())
    elif ":" in expert:
        path = Path(expert.split(":")[-1])
        if not path.is_file():
            raise FileNotFoundError(f"expert model file not found: {path}")
        h.update(path.read_bytes())
    else:
        h.update(f"{expert} {__version__}".encode())
    return h.hexdigest()[:10]


def _epsilon(expert: str, env_id: str, epsilon: float | None) -> float:
    from ckil.experts.zoo import zoo_epsilon

    if epsilon is not None:
        return float(epsilon)
    return zoo_epsilon(env_id) if expert == "zoo" else 0.0


def pool_path(
    env_id: str,
    expert: str = "zoo",
    n_episodes: int = POOL_SIZE,
    seed: int = 0,
    cache_dir: str | os.PathLike[str] | None = None,
    epsilon: float | None = None,
) -> Path:
    """Where the pool with these arguments is (or would be) cached."""
    env_id = resolve_env_id(env_id)
    eps = _epsilon(expert, env_id, epsilon)
    name = re.sub(r"[^A-Za-z0-9]+", "-", expert.split(":")[0] if ":" in expert else expert)
    digest = _expert_digest(expert, env_id)
    return cache_root(cache_dir) / (
        f"{env_id}_{name}-{digest}_eps{eps:g}_n{int(n_episodes)}_seed{int(seed)}.npz"
    )


def get_pool(
    env_id: str,
    expert: str = "zoo",
    n_episodes: int = POOL_SIZE,
    seed: int = 0,
    cache_dir: str | os.PathLike[str] | None = None,
    progress: bool = False,
    *,
    epsilon: float | None = None,
    rebuild: bool = False,
    n_envs: int = 16,
    return_info: bool = False,
) -> Any:
    """The pool of ``n_episodes`` trajectories of ``expert`` on ``env_id`` (cached).

    Returns the :class:`~ckil.data.Dataset`; with ``return_info=True`` a pair ``(dataset,
    info)`` where ``info`` has ``path``, ``cached`` and ``build_s`` (0 when loaded).
    """
    from ckil.data.io import load_dataset, save_dataset
    from ckil.experts.collect import collect

    if int(n_episodes) < 1:
        raise CkilError(f"n_episodes must be >= 1, got {n_episodes}")
    env_id = resolve_env_id(env_id)
    eps = _epsilon(expert, env_id, epsilon)
    path = pool_path(env_id, expert, n_episodes, seed, cache_dir, eps)
    info: dict[str, Any] = {"path": str(path), "cached": False, "build_s": 0.0}
    if path.exists() and not rebuild:
        ds = load_dataset(path)
        info["cached"] = True
    else:
        t0 = time.perf_counter()
        ds = collect(
            env_id,
            expert,
            int(n_episodes),
            int(seed),
            epsilon=eps,
            n_envs=n_envs,
            progress=progress,
        )
        ds = Dataset(ds.episodes, ds.n_actions, -1, env_id, {**ds.metadata, "pool": True})
        info["build_s"] = time.perf_counter() - t0
        save_dataset(ds, path)
    return (ds, info) if return_info else ds


def load_pool(env_id: str, seed: int = 0, n: int = POOL_SIZE, **kwargs: Any) -> Dataset:
    """``get_pool(env_id, n_episodes=n, seed=seed, **kwargs)``: build or load a pool."""
    pool: Dataset = get_pool(env_id, n_episodes=n, seed=seed, **kwargs)
    return pool
