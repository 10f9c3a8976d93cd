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

Loading checks everything before building anything: the archive (a zip of ``.npy``
members; every member's CRC-32 is verified as it is read), each member's ``.npy`` header
(no object arrays, a declared shape that fits the member's actual size and the documented
limit :data:`MAX_DATASET_BYTES`), then every key's shape, dtype and range. Any problem is a
:class:`~ckil.errors.FormatError` (or :class:`~ckil.errors.DataError` for bad values)
naming the file and the problem. Saving is atomic (:mod:`ckil.fileio`).
"""

from __future__ import annotations

import json
import lzma
import os
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ckil.data.episodes import MAX_ACTIONS, Dataset, Episode
from ckil.errors import DataError, FormatError, first_line
from ckil.fileio import atomic_write

FORMAT_NAME = "ckil-dataset"
FORMAT_VERSION = 1
MAX_DATASET_BYTES = 8 * 2**30
"""Largest total uncompressed size of a dataset file's arrays that :func:`load_dataset` reads
(8 GiB); a bigger (or bigger-claiming) file is refused before anything is allocated."""

__all__ = ["FORMAT_VERSION", "MAX_DATASET_BYTES", "load_dataset", "save_dataset"]

# What zipfile and numpy raise on a corrupt archive or member (zipfile raises
# NotImplementedError for unknown compression and RuntimeError for "encrypted" flag bits).
_READ_ERRORS = (
    ValueError,
    OSError,
    EOFError,
    KeyError,
    SyntaxError,
    TypeError,
    RecursionError,
    NotImplementedError,
    RuntimeError,
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    zlib.error,
    lzma.LZMAError,
)

_REQUIRED = ("observations", "actions", "episode_lengths", "terminated", "truncated", "metadata")


def dataset_path(path: str | os.PathLike[str]) -> Path:
    """The file :func:`save_dataset` writes for ``path`` (``.npz`` appended if missing)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
    return path


def save_dataset(dataset: Dataset, path: str | os.PathLike[str]) -> Path:
    """Write ``dataset`` to ``path`` (``.npz`` is appended if missing), atomically. Returns
    the path."""
    path = dataset_path(path)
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
    with atomic_write(path, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def _not_ours(path: Path, why: str) -> FormatError:
    return FormatError(f"{path} is not a ckil dataset ({why})")


def _check_members(path: Path) -> None:
    """Read every member's .npy header (not its data) and refuse what cannot be loaded
    safely: object arrays, and shapes larger than the member or the size limit."""
    try:
        zf = zipfile.ZipFile(path)
    except _READ_ERRORS:
        raise FormatError(f"{path} is not a ckil .npz dataset (not a zip archive)") from None
    total = 0
    with zf:
        for info in zf.infolist():
            name = info.filename
            if not name.endswith(".npy"):
                raise _not_ours(path, f"unexpected member {name!r}")
            try:
                with zf.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(f)
                    elif version == (2, 0):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(f)
                    else:
                        raise ValueError(f"npy version {version}")
            except _READ_ERRORS:
                raise _not_ours(path, f"member {name!r} is not a readable .npy array") from None
            if dtype.hasobject:
                raise _not_ours(path, f"{name[:-4]!r} is an object (pickled) array")
            count = 1
            for n in shape:
                count *= int(n)
            nbytes = count * dtype.itemsize
            if nbytes > info.file_size:
                raise FormatError(
                    f"{path}: {name[:-4]!r} claims shape {tuple(shape)} ({nbytes} bytes), more "
                    f"than the {info.file_size} bytes stored; the file is corrupt"
                )
            total += nbytes
            if total > MAX_DATASET_BYTES:
                raise FormatError(
                    f"{path}: the arrays exceed the {MAX_DATASET_BYTES} byte dataset size limit"
                )


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    _check_members(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except _READ_ERRORS as err:
        msg = first_line(err)
        raise FormatError(f"{path}: cannot read the archive ({msg})") from None


def _int_array(path: Path, key: str, a: np.ndarray, ndim: int) -> np.ndarray:
    if a.ndim != ndim:
        raise FormatError(f"{path}: {key!r} must be {ndim}-D, got shape {a.shape}")
    if a.size and not (np.issubdtype(a.dtype, np.integer) or a.dtype == np.bool_):
        raise FormatError(f"{path}: {key!r} must hold integers, got dtype {a.dtype}")
    return a.astype(np.int64)


def _scalar_str(path: Path, key: str, a: np.ndarray) -> str:
    if a.shape != () or a.dtype.kind not in "US":
        raise FormatError(f"{path}: {key!r} must be a string, got dtype {a.dtype} shape {a.shape}")
    return str(a)


def load_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Read a dataset written by :func:`save_dataset`, validating every field."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset file not found: {path}")
    if path.is_dir():
        raise FormatError(f"{path} is a directory, not a dataset file")
    z = _read_arrays(path)
    keys = set(z)
    if "format" not in keys or z["format"].shape != () or str(z["format"]) != FORMAT_NAME:
        raise _not_ours(path, "missing or wrong 'format' key")
    fv = z.get("format_version")
    version = int(fv) if fv is not None and fv.shape == () and fv.dtype.kind in "iu" else -1
    if version != FORMAT_VERSION:
        raise FormatError(
            f"{path} has dataset format version {version}; this ckil reads version {FORMAT_VERSION}"
        )
    missing = set(_REQUIRED) - keys
    if missing:
        raise FormatError(f"{path} lacks required keys: {', '.join(sorted(missing))}")
    try:
        meta = json.loads(_scalar_str(path, "metadata", z["metadata"]))
    except (json.JSONDecodeError, RecursionError):
        raise FormatError(f"{path}: 'metadata' is not valid JSON") from None
    if not isinstance(meta, dict):
        raise FormatError(f"{path}: 'metadata' must be a JSON object")
    n_actions = meta.pop("n_actions", None)
    if isinstance(n_actions, bool) or not isinstance(n_actions, int):
        raise FormatError(f"{path}: metadata 'n_actions' must be an integer, got {n_actions!r}")
    if not 1 <= n_actions <= MAX_ACTIONS:
        raise FormatError(
            f"{path}: metadata 'n_actions' = {n_actions} is outside [1, {MAX_ACTIONS}]"
        )
    env_id = meta.pop("env_id", None)
    if env_id is not None and not isinstance(env_id, str):
        raise FormatError(f"{path}: metadata 'env_id' must be a string or null, got {env_id!r}")
    obs = z["observations"]
    if obs.ndim != 2:
        raise FormatError(f"{path}: 'observations' must be 2-D (N + E, d), got shape {obs.shape}")
    acts = _int_array(path, "actions", z["actions"], 1)
    lengths = _int_array(path, "episode_lengths", z["episode_lengths"], 1)
    n_eps = lengths.shape[0]
    if n_eps == 0:
        raise FormatError(f"{path}: the dataset has no episodes")
    if np.any(lengths < 1):
        raise FormatError(f"{path}: 'episode_lengths' must all be >= 1")
    flags = {}
    for key in ("terminated", "truncated"):
        a = z[key]
        if a.shape != (n_eps,):
            raise FormatError(
                f"{path}: {key!r} has shape {a.shape}; expected ({n_eps},), one flag per episode"
            )
        if a.dtype != np.bool_ and not np.issubdtype(a.dtype, np.integer):
            raise FormatError(f"{path}: {key!r} must hold booleans, got dtype {a.dtype}")
        flags[key] = a.astype(bool)
    rew = z.get("rewards")
    total = int(lengths.sum())
    if total != acts.shape[0] or total + n_eps != obs.shape[0]:
        raise FormatError(
            f"{path}: episode_lengths do not match the observations and actions arrays"
        )
    if rew is not None and rew.shape != (total,):
        raise FormatError(f"{path}: 'rewards' has shape {rew.shape}; expected ({total},)")
    if rew is not None and rew.dtype.kind not in "biuf":
        raise FormatError(f"{path}: 'rewards' must hold real numbers, got dtype {rew.dtype}")
    episodes = []
    o0 = a0 = 0
    for i, T in enumerate(lengths.tolist()):
        try:
            episodes.append(
                Episode(
                    obs[o0 : o0 + T + 1],
                    acts[a0 : a0 + T],
                    None if rew is None else rew[a0 : a0 + T],
                    bool(flags["terminated"][i]),
                    bool(flags["truncated"][i]),
                )
            )
        except DataError as err:
            raise DataError(f"{path}: episode {i}: {err}") from None
        o0 += T + 1
        a0 += T
    try:
        return Dataset(tuple(episodes), n_actions, -1, env_id, meta)
    except DataError as err:
        raise DataError(f"{path}: {err}") from None
