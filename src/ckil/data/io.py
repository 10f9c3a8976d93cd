"""The ``.npz`` demonstration format.

A ckil dataset file is a NumPy ``.npz`` archive, loaded with ``allow_pickle=False``, holding:

=================  ==================  ====================================================
key                shape / dtype       meaning
=================  ==================  ====================================================
``format``         () str              always ``"ckil-dataset"``
``format_version`` () int64            currently ``1``; other versions are refused on load
``observations``   (N + E, d) float64  each episode's T+1 observations, episodes back to back
``actions``        (N,) int64          each episode's T actions, episodes back to back
``episode_lengths``(E,) int64          T per episode (number of actions)
``terminated``     (E,) bool           episode ended in a true terminal state
``truncated``      (E,) bool           episode was cut by a time limit / end of recording
``rewards``        (N,) float64        optional; absent if any episode has no rewards
``metadata``       () str              JSON: ``n_actions``, ``env_id``, provenance
=================  ==================  ====================================================
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ckil.data.episodes import Dataset, Episode
from ckil.errors import DataError, FormatError

FORMAT_NAME = "ckil-dataset"
FORMAT_VERSION = 1

__all__ = ["FORMAT_VERSION", "load_dataset", "save_dataset"]


def save_dataset(dataset: Dataset, path: str | os.PathLike[str]) -> Path:
    """Write ``dataset`` to ``path`` (``.npz`` is appended if missing). Returns the path."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    eps = dataset.episodes
    arrays: dict[str, Any] = {
        "format": np.array(FORMAT_NAME),
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "observations": np.concatenate([ep.observations for ep in eps]),
        "actions": np.concatenate([ep.actions for ep in eps]),
        "episode_lengths": np.array([len(ep) for ep in eps], dtype=np.int64),
        "terminated": np.array([ep.terminated for ep in eps], dtype=bool),
        "truncated": np.array([ep.truncated for ep in eps], dtype=bool),
        "metadata": np.array(
            json.dumps(
                {"n_actions": dataset.n_actions, "env_id": dataset.env_id, **dataset.metadata}
            )
        ),
    }
    if all(ep.rewards is not None for ep in eps):
        arrays["rewards"] = np.concatenate([ep.rewards for ep in eps])  # type: ignore[misc]
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return path


def load_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Read a dataset written by :func:`save_dataset`, validating every field."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset file not found: {path}")
    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise FormatError(f"{path} is not a ckil .npz dataset ({err})") from None
    with z:
        keys = set(z.files)
        if "format" not in keys or str(z["format"]) != FORMAT_NAME:
            raise FormatError(f"{path} is not a ckil dataset (missing or wrong 'format' key)")
        version = int(z["format_version"]) if "format_version" in keys else -1
        if version != FORMAT_VERSION:
            raise FormatError(
                f"{path} has dataset format version {version}; this ckil reads version {FORMAT_VERSION}"
            )
        missing = {
            "observations",
            "actions",
            "episode_lengths",
            "terminated",
            "truncated",
            "metadata",
        } - keys
        if missing:
            raise FormatError(f"{path} lacks required keys: {', '.join(sorted(missing))}")
        meta = json.loads(str(z["metadata"]))
        obs, acts = z["observations"], z["actions"]
        lengths = z["episode_lengths"].astype(np.int64)
        term, trunc = z["terminated"], z["truncated"]
        rew = z["rewards"] if "rewards" in keys else None
    if int(lengths.sum()) != acts.shape[0] or int(lengths.sum()) + lengths.shape[0] != obs.shape[0]:
        raise FormatError(
            f"{path}: episode_lengths do not match the observations and actions arrays"
        )
    episodes = []
    o0 = a0 = 0
    for i, T in enumerate(lengths.tolist()):
        try:
            episodes.append(
                Episode(
                    obs[o0 : o0 + T + 1],
                    acts[a0 : a0 + T],
                    None if rew is None else rew[a0 : a0 + T],
                    bool(term[i]),
                    bool(trunc[i]),
                )
            )
        except DataError as err:
            raise DataError(f"{path}: episode {i}: {err}") from None
        o0 += T + 1
        a0 += T
    n_actions = int(meta.pop("n_actions"))
    env_id = meta.pop("env_id", None)
    return Dataset(tuple(episodes), n_actions, -1, env_id, meta)
