"""Frozen, validated demonstration types: :class:`Episode` and :class:`Dataset`.

Shapes (``d`` is the flattened observation dimension, ``T`` the number of steps):

* ``Episode.observations``: ``(T + 1, d)`` float64, row ``t`` is s_t and the last row is the
  observation after the final action (the final observation).
* ``Episode.actions``: ``(T,)`` int64, a_t in ``[0, n_actions)``.
* ``Episode.rewards``: ``(T,)`` float64 or ``None``; kept only for reporting, never used by a
  learner.
* ``Episode.terminated``: the episode ended in a true terminal state (Gymnasium
  ``terminated``).
* ``Episode.truncated``: the episode was cut by a time limit or by the end of the recording
  (Gymnasium ``truncated``). A truncated end is *not* a terminal state.

All arrays are copied on construction and made read-only, so a dataset can be shared
between learners without one corrupting another's data.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ckil.errors import DataError, first_line

__all__ = ["MAX_ACTIONS", "Dataset", "Episode", "from_arrays"]

MAX_ACTIONS = 2**16
"""Largest discrete action space a :class:`Dataset` accepts (65,536): every learner keeps
per-action tables or output layers, so a corrupt ``n_actions`` of 10**12 must fail here, not
as an out-of-memory error deep inside training."""


def _array(name: str, x: Any, dtype: Any = None) -> np.ndarray:
    """``np.asarray(x, dtype)``, with numpy's conversion errors as one-line DataErrors."""
    try:
        return np.asarray(x) if dtype is None else np.asarray(x, dtype=dtype)
    except (ValueError, TypeError, OverflowError) as err:
        msg = first_line(err)
        raise DataError(f"{name} cannot be read as an array ({msg})") from None


def _count(name: str, v: Any) -> int:
    """An integer count (a Python or NumPy integer, not a bool or a float)."""
    if isinstance(v, bool | np.bool_):
        raise DataError(f"{name} must be an integer, got {v!r}")
    try:
        return int(v.__index__())
    except (AttributeError, TypeError):
        raise DataError(f"{name} must be an integer, got {v!r}") from None


def _flat2d(a: np.ndarray) -> np.ndarray:
    """``(n, ...)`` -> ``(n, prod(...))``; unlike ``reshape(n, -1)`` this also works for n = 0."""
    return a.reshape(a.shape[0], int(np.prod(a.shape[1:])))


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Episode:
    """One demonstration episode. See the module docstring for the shape of every field."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray | None = None
    terminated: bool = False
    truncated: bool = False

    def __post_init__(self) -> None:
        obs = _array("observations", self.observations)
        if obs.ndim == 0:
            raise DataError("observations must be a 2-D array (T+1, d), got a scalar")
        if obs.ndim == 1:
            obs = obs[:, None]
        elif obs.ndim > 2:
            obs = _flat2d(obs)
        if obs.ndim != 2:
            raise DataError(f"observations must be a 2-D array (T+1, d), got shape {obs.shape}")
        if not np.issubdtype(obs.dtype, np.number) or np.issubdtype(obs.dtype, np.complexfloating):
            raise DataError(f"observations must be real numbers, got dtype {obs.dtype}")
        obs = obs.astype(np.float64)
        acts = _array("actions", self.actions)
        if acts.ndim != 1:
            raise DataError(f"actions must be a 1-D array (T,), got shape {acts.shape}")
        if acts.size and not np.issubdtype(acts.dtype, np.integer):
            if (
                np.issubdtype(acts.dtype, np.floating)
                and np.all(np.isfinite(acts))
                and np.all(acts == np.round(acts))
            ):
                acts = acts.astype(np.int64)
            else:
                raise DataError(f"actions must be integers, got dtype {acts.dtype}")
        acts = acts.astype(np.int64)
        if acts.shape[0] == 0:
            raise DataError("episode is empty: it has no actions")
        if obs.shape[0] != acts.shape[0] + 1:
            raise DataError(
                f"length mismatch: {obs.shape[0]} observations for {acts.shape[0]} actions "
                "(an episode holds T+1 observations, including the final one, for T actions)"
            )
        bad = ~np.isfinite(obs)
        if bad.any():
            step = int(np.argwhere(bad)[0][0])
            raise DataError(f"observations contain NaN or inf (first at step {step})")
        if np.any(acts < 0):
            raise DataError(f"actions must be >= 0, got {int(acts.min())}")
        rew = self.rewards
        if rew is not None:
            rew = _array("rewards", rew)
            if rew.dtype.kind not in "biuf":
                raise DataError(f"rewards must be real numbers, got dtype {rew.dtype}")
            rew = rew.astype(np.float64)
            if rew.shape != acts.shape:
                raise DataError(
                    f"length mismatch: rewards has shape {rew.shape}, actions has {acts.shape}"
                )
            if not np.all(np.isfinite(rew)):
                raise DataError("rewards contain NaN or inf")
            rew = _readonly(rew)
        if bool(self.terminated) and bool(self.truncated):
            # Gymnasium allows both; the terminal state wins (it is the stronger fact).
            object.__setattr__(self, "truncated", False)
        object.__setattr__(self, "observations", _readonly(obs))
        object.__setattr__(self, "actions", _readonly(acts))
        object.__setattr__(self, "rewards", rew)
        object.__setattr__(self, "terminated", bool(self.terminated))
        object.__setattr__(self, "truncated", bool(self.truncated))

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def total_reward(self) -> float | None:
        return None if self.rewards is None else float(self.rewards.sum())


@dataclass(frozen=True, eq=False)
class Dataset:
    """Expert episodes plus the spaces they live in.

    Attributes:
        episodes: tuple of :class:`Episode`, at least one.
        n_actions: size of the discrete action space; every action is in ``[0, n_actions)``.
        obs_dim: observation dimension ``d`` (observations are flattened).
        env_id: Gymnasium id of the environment the data came from, or ``None``.
        metadata: free-form JSON-serialisable provenance (expert, seed, ...).
    """

    episodes: tuple[Episode, ...]
    n_actions: int
    obs_dim: int = -1
    env_id: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        eps = tuple(self.episodes)
        if not eps:
            raise DataError("dataset has no episodes")
        checked = []
        for i, ep in enumerate(eps):
            if not isinstance(ep, Episode):
                raise DataError(f"episode {i}: expected an Episode, got {type(ep).__name__}")
            checked.append(ep)
        n_actions = _count("n_actions", self.n_actions)
        if not 1 <= n_actions <= MAX_ACTIONS:
            raise DataError(f"n_actions must be >= 1 and <= {MAX_ACTIONS}, got {n_actions}")
        if not isinstance(self.obs_dim, int | np.integer) or isinstance(self.obs_dim, bool):
            raise DataError(f"obs_dim must be an integer, got {self.obs_dim!r}")
        if self.env_id is not None and not isinstance(self.env_id, str):
            raise DataError(f"env_id must be a string or None, got {self.env_id!r}")
        if not isinstance(self.metadata, dict):
            raise DataError(f"metadata must be a dict, got {type(self.metadata).__name__}")
        d0 = eps[0].obs_dim
        if self.obs_dim not in (-1, d0):
            raise DataError(
                f"episode 0: observation dimension {d0} differs from obs_dim {self.obs_dim}"
            )
        for i, ep in enumerate(eps):
            if ep.obs_dim != d0:
                raise DataError(
                    f"episode {i}: field 'observations' has dimension {ep.obs_dim}, "
                    f"but episode 0 has {d0}"
                )
            hi = int(ep.actions.max())
            if hi >= n_actions:
                step = int(np.argmax(ep.actions >= n_actions))
                raise DataError(
                    f"episode {i}: field 'actions' has value {hi} at step {step}, "
                    f"out of range for {n_actions} actions"
                )
        object.__setattr__(self, "episodes", eps)
        object.__setattr__(self, "n_actions", n_actions)
        object.__setattr__(self, "obs_dim", int(d0))
        object.__setattr__(self, "metadata", dict(self.metadata))

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self) -> Iterator[Episode]:
        return iter(self.episodes)

    def __getitem__(self, i: int) -> Episode:
        return self.episodes[i]

    @property
    def n_steps(self) -> int:
        """Total number of (s, a) steps over all episodes."""
        return sum(len(ep) for ep in self.episodes)

    def all_states_actions(self) -> tuple[np.ndarray, np.ndarray]:
        """Every (s_t, a_t) pair, concatenated: shapes ``(n_steps, d)`` and ``(n_steps,)``."""
        s = np.concatenate([ep.observations[:-1] for ep in self.episodes])
        a = np.concatenate([ep.actions for ep in self.episodes])
        return s, a

    def returns(self) -> np.ndarray | None:
        """Per-episode total reward, or ``None`` if any episode has no rewards."""
        if any(ep.rewards is None for ep in self.episodes):
            return None
        return np.array([ep.total_reward for ep in self.episodes])

    def summary(self) -> dict[str, Any]:
        lengths = np.array([len(ep) for ep in self.episodes])
        out: dict[str, Any] = {
            "env_id": self.env_id,
            "episodes": len(self),
            "steps": int(lengths.sum()),
            "obs_dim": self.obs_dim,
            "n_actions": self.n_actions,
            "mean_length": float(lengths.mean()),
            "terminated": int(sum(ep.terminated for ep in self.episodes)),
            "truncated": int(sum(ep.truncated for ep in self.episodes)),
        }
        r = self.returns()
        if r is not None:
            out["mean_return"] = float(r.mean())
            out["std_return"] = float(r.std())
        return out

    # ---------------------------------------------------------------- selection
    def subset(self, indices: Sequence[int]) -> Dataset:
        """A dataset of the episodes at ``indices`` (in that order)."""
        idx = [int(i) for i in indices]
        return Dataset(
            tuple(self.episodes[i] for i in idx),
            self.n_actions,
            self.obs_dim,
            self.env_id,
            {**self.metadata, "subset_of": len(self), "subset_indices": idx},
        )

    def sample_episodes(self, k: int, seed: int | np.random.Generator) -> Dataset:
        """Draw ``k`` distinct episodes uniformly, deterministically given ``seed``."""
        if not 1 <= k <= len(self):
            raise DataError(f"cannot draw {k} episodes from a pool of {len(self)}")
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        idx = np.sort(rng.choice(len(self), size=k, replace=False))
        return self.subset(idx.tolist())

    # ------------------------------------------------------------------ checks
    def check_env(self, env: Any) -> None:
        """Raise :class:`DataError` unless ``env``'s spaces match this dataset's
        (:func:`ckil.envs.check_compatible`)."""
        from ckil.envs.compat import check_compatible

        check_compatible(self, env, what="dataset", error=DataError)


def _boundaries_from_flags(ends: np.ndarray) -> list[tuple[int, int]]:
    """Turn per-step end flags into [start, stop) ranges of steps."""
    out = []
    start = 0
    for t in np.flatnonzero(ends):
        out.append((start, int(t) + 1))
        start = int(t) + 1
    if start < ends.shape[0]:
        out.append((start, int(ends.shape[0])))
    return out


def from_arrays(
    observations: Any,
    actions: Any,
    *,
    terminated: Any = None,
    truncated: Any = None,
    episode_lengths: Any = None,
    next_observations: Any = None,
    rewards: Any = None,
    n_actions: int | None = None,
    env_id: str | None = None,
    metadata: dict[str, Any] | None = None,
) -> Dataset:
    """Build a :class:`Dataset` from flat arrays in one call, with no environment.

    Args:
        observations: ``(N, d)`` observations aligned with ``actions``; or ``(N + E, d)`` where
            each of the ``E`` episodes also contributes its final observation (the layout
            ``ckil``'s own ``.npz`` uses).
        actions: ``(N,)`` integer actions.
        terminated: ``(N,)`` flags, true where the step ended in a terminal state.
        truncated: ``(N,)`` flags, true where the step was cut by a time limit.
            Episode boundaries are where either flag is set. Steps after the last flag form a
            final episode treated as truncated (the recording stopped).
        episode_lengths: ``(E,)`` numbers of actions per episode, an alternative to the flags.
            Without flags, every episode counts as truncated (not terminal).
        next_observations: ``(N, d)`` s_{t+1} for each step. Needed when ``observations`` has
            only ``N`` rows, because the final observation of each episode is otherwise unknown.
        rewards: optional ``(N,)`` rewards, kept only for reporting.
        n_actions: size of the action space; inferred as ``max(actions) + 1`` if omitted.
        env_id: Gymnasium id the data came from, if known.
    """
    obs = _array("observations", observations)
    if obs.ndim == 0:
        raise DataError("observations must be an array (N, d), got a scalar")
    if obs.ndim == 1:
        obs = obs[:, None]
    obs = _flat2d(obs)
    acts = _array("actions", actions)
    if acts.ndim != 1:
        raise DataError(f"actions must be a 1-D array, got shape {acts.shape}")
    n = acts.shape[0]
    if n == 0:
        raise DataError("actions is empty")

    def flags(name: str, x: Any) -> np.ndarray:
        if x is None:
            return np.zeros(n, bool)
        a = _array(name, x)
        if a.dtype.kind not in "biuf":
            raise DataError(f"{name} must hold booleans, got dtype {a.dtype}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise DataError(f"{name} contains NaN or inf")
        return a.astype(bool).reshape(-1)

    term = flags("terminated", terminated)
    trunc = flags("truncated", truncated)
    for nm, arr in (("terminated", term), ("truncated", trunc)):
        if arr.shape[0] != n:
            raise DataError(f"length mismatch: {nm} has {arr.shape[0]} entries, actions has {n}")
    if episode_lengths is not None:
        lengths = _array("episode_lengths", episode_lengths).reshape(-1)
        if lengths.size and not np.issubdtype(lengths.dtype, np.integer):
            raise DataError(f"episode_lengths must hold integers, got dtype {lengths.dtype}")
        lengths = lengths.astype(np.int64)
        if np.any(lengths <= 0):
            raise DataError("episode_lengths must all be positive (an episode cannot be empty)")
        if int(lengths.sum()) != n:
            raise DataError(
                f"length mismatch: episode_lengths sum to {int(lengths.sum())}, actions has {n}"
            )
        stops = np.cumsum(lengths)
        ranges = [(int(b - ln), int(b)) for b, ln in zip(stops, lengths)]
    else:
        ranges = _boundaries_from_flags(term | trunc)
    n_eps = len(ranges)
    rew = None if rewards is None else _array("rewards", rewards).reshape(-1)
    if rew is not None and rew.shape[0] != n:
        raise DataError(f"length mismatch: rewards has {rew.shape[0]} entries, actions has {n}")
    nxt = None if next_observations is None else _array("next_observations", next_observations)
    if nxt is not None:
        if nxt.ndim == 0:
            raise DataError("next_observations must be an array (N, d), got a scalar")
        nxt = _flat2d(nxt[:, None] if nxt.ndim == 1 else nxt)
        if nxt.shape[0] != n:
            raise DataError(
                f"length mismatch: next_observations has {nxt.shape[0]} rows, actions has {n}"
            )
    with_final = obs.shape[0] == n + n_eps
    if nxt is None and not with_final:
        if obs.shape[0] == n:
            raise DataError(
                f"observations has {n} rows for {n} actions, so the final observation of each "
                "episode is missing: pass next_observations, or observations with one extra row "
                "per episode"
            )
        raise DataError(
            f"length mismatch: observations has {obs.shape[0]} rows; expected {n} (with "
            f"next_observations) or {n + n_eps} ({n} steps plus one final row per episode)"
        )
    if nxt is not None and nxt.shape[1] != obs.shape[1]:
        raise DataError(
            f"next_observations has dimension {nxt.shape[1]}, observations has {obs.shape[1]}"
        )
    if nxt is not None and obs.shape[0] != n:
        raise DataError(f"length mismatch: observations has {obs.shape[0]} rows, actions has {n}")
    episodes = []
    for e, (a, b) in enumerate(ranges):
        if with_final and nxt is None:
            o = obs[a + e : b + e + 1]
        else:
            assert nxt is not None
            o = np.concatenate([obs[a:b], nxt[b - 1 : b]])
        last = b - 1
        is_term = bool(term[last])
        is_trunc = bool(trunc[last]) or not is_term
        try:
            episodes.append(
                Episode(o, acts[a:b], None if rew is None else rew[a:b], is_term, is_trunc)
            )
        except DataError as err:
            raise DataError(f"episode {e}: {err}") from None
    if n_actions is None:
        n_actions = int(max(int(np.max(ep.actions)) for ep in episodes)) + 1
    if metadata is not None and not isinstance(metadata, dict):
        raise DataError(f"metadata must be a dict, got {type(metadata).__name__}")
    return Dataset(tuple(episodes), n_actions, -1, env_id, dict(metadata or {}))
