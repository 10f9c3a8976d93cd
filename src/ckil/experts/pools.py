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
* Cache key: the full spec of the pool (:func:`pool_spec`: environment, expert, a digest of
  the expert -- the bytes of the shipped or given model file, or the ckil version for
  built-in heuristics --, epsilon, ``n_episodes``, ``seed`` and the pool format). The file
  name holds a readable part and a hash of that spec, so a retrained shipped expert never
  reuses a stale pool.
* Integrity: each cache file stores its spec and a SHA-256 of its episodes (observations,
  actions, rewards, flags) in its metadata. On load both are checked; a file that does not
  load, whose spec differs from the one asked for (for example another environment's pool
  copied over it) or whose checksum does not match is rebuilt, with a one-line notice on the
  ``ckil`` logger (printed to stderr when logging is not configured). Files are written
  atomically (:mod:`ckil.fileio`), so concurrent builders of one pool are harmless.
* This is the one pool cache of ckil: ``ckil pool``, ``ckil bench`` (through
  :mod:`ckil.bench.pools`) and the study scripts all use :func:`get_pool`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import time
from pathlib import Path
from typing import Any

from ckil.data.episodes import Dataset
from ckil.envs.registry import resolve_env_id
from ckil.errors import CkilError, first_line

__all__ = [
    "POOL_ENVS",
    "POOL_SIZE",
    "cache_root",
    "episodes_digest",
    "get_pool",
    "load_pool",
    "pool_path",
    "pool_spec",
]

POOL_ENVS = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3", "MountainCar-v0")
POOL_SIZE = 1000
POOL_FORMAT = 2  # bump when the way a pool is built changes; old cache files are then rebuilt

logger = logging.getLogger("ckil")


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
        from ckil.experts.zoo import HEURISTIC_ZOO_ENVS, zoo_file

        if env_id in HEURISTIC_ZOO_ENVS:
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


def pool_spec(
    env_id: str,
    expert: str = "zoo",
    n_episodes: int = POOL_SIZE,
    seed: int = 0,
    epsilon: float | None = None,
) -> dict[str, Any]:
    """The full spec that identifies a pool: what the cache is keyed by and checks on load."""
    env_id = resolve_env_id(env_id)
    return {
        "pool_format": POOL_FORMAT,
        "env_id": env_id,
        "expert": expert,
        "expert_digest": _expert_digest(expert, env_id),
        "epsilon": _epsilon(expert, env_id, epsilon),
        "n_episodes": int(n_episodes),
        "seed": int(seed),
        "actions": "deterministic",
    }


def episodes_digest(ds: Dataset) -> str:
    """SHA-256 (hex) of a dataset's episodes: every observation, action and reward byte and
    the terminated / truncated flags, in order, plus ``n_actions``."""
    import numpy as np

    h = hashlib.sha256(f"n_actions={ds.n_actions};episodes={len(ds.episodes)}".encode())
    for ep in ds.episodes:
        h.update(np.ascontiguousarray(ep.observations, np.float64).tobytes())
        h.update(np.ascontiguousarray(ep.actions, np.int64).tobytes())
        if ep.rewards is not None:
            h.update(np.ascontiguousarray(ep.rewards, np.float64).tobytes())
        h.update(f"|{len(ep)}|{int(ep.terminated)}{int(ep.truncated)}|".encode())
    return h.hexdigest()


def _spec_path(spec: dict[str, Any], cache_dir: str | os.PathLike[str] | None) -> Path:
    expert = str(spec["expert"])
    name = re.sub(r"[^A-Za-z0-9]+", "-", expert.split(":")[0] if ":" in expert else expert)
    key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]
    return cache_root(cache_dir) / (
        f"{spec['env_id']}_{name}_eps{spec['epsilon']:g}_n{spec['n_episodes']}"
        f"_seed{spec['seed']}_{key}.npz"
    )


def pool_path(
    env_id: str,
    expert: str = "zoo",
    n_episodes: int = POOL_SIZE,
    seed: int = 0,
    cache_dir: str | os.PathLike[str] | None = None,
    epsilon: float | None = None,
) -> Path:
    """Where the pool with these arguments is (or would be) cached."""
    return _spec_path(pool_spec(env_id, expert, n_episodes, seed, epsilon), cache_dir)


def _load_cached(path: Path, spec: dict[str, Any]) -> tuple[Dataset | None, str]:
    """The cached pool if it loads and matches ``spec`` and its checksum; else (None, why)."""
    from ckil.data.io import load_dataset

    try:
        ds = load_dataset(path)
    except (CkilError, OSError) as err:
        return None, f"it does not load ({first_line(err)})"
    stored = ds.metadata.get("pool_spec")
    if stored != spec:
        if isinstance(stored, dict) and stored.get("env_id") != spec["env_id"]:
            return None, f"it holds a pool of {stored.get('env_id')}, not {spec['env_id']}"
        return None, "its spec does not match the requested pool"
    if len(ds.episodes) != spec["n_episodes"] or ds.env_id != spec["env_id"]:
        return None, "its episodes do not match its spec"
    if ds.metadata.get("pool_sha256") != episodes_digest(ds):
        return None, "its checksum does not match its contents"
    return ds, ""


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
    from ckil.data.io import save_dataset
    from ckil.experts.collect import collect
    from ckil.fileio import check_output

    if int(n_episodes) < 1:
        raise CkilError(f"n_episodes must be >= 1, got {n_episodes}")
    if int(seed) < 0:
        raise CkilError(f"seed must be >= 0, got {seed}")
    spec = pool_spec(env_id, expert, n_episodes, seed, epsilon)
    env_id = spec["env_id"]
    path = _spec_path(spec, cache_dir)
    info: dict[str, Any] = {"path": str(path), "cached": False, "build_s": 0.0}
    ds: Dataset | None = None
    if path.exists() and not rebuild:
        ds, why = _load_cached(path, spec)
        if ds is None:
            logger.warning(f"notice: pool cache {path}: {why}; rebuilding it")
        else:
            info["cached"] = True
    if ds is None:
        check_output(path, what="pool cache file")  # before the (long) collection
        t0 = time.perf_counter()
        built = collect(
            env_id,
            expert,
            int(n_episodes),
            int(seed),
            epsilon=spec["epsilon"],
            n_envs=n_envs,
            progress=progress,
        )
        meta = {**built.metadata, "pool": True, "pool_spec": spec}
        ds = Dataset(built.episodes, built.n_actions, -1, env_id, meta)
        ds = Dataset(
            ds.episodes, ds.n_actions, -1, env_id, {**meta, "pool_sha256": episodes_digest(ds)}
        )
        info["build_s"] = time.perf_counter() - t0
        save_dataset(ds, path)
    return (ds, info) if return_info else ds


def load_pool(env_id: str, seed: int = 0, n: int = POOL_SIZE, **kwargs: Any) -> Dataset:
    """``get_pool(env_id, n_episodes=n, seed=seed, **kwargs)``: build or load a pool."""
    pool: Dataset = get_pool(env_id, n_episodes=n, seed=seed, **kwargs)
    return pool
