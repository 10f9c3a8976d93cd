"""(s, a, s', a') tuples within episodes, and every-k-th subsampling.

How episode ends are treated
----------------------------
* No tuple crosses an episode boundary: s' is always the observation that followed s in the
  same episode.
* Step t of an episode of length T gives the transition (s_t, a_t, s_{t+1}). For t < T - 1 the
  next action a_{t+1} is known; for the last step (t = T - 1) it is not, so that transition has
  ``has_next_action = False`` and ``next_actions = -1``.
* ``terminated[t]`` is true only for the last step of an episode that ended in a true terminal
  state (Gymnasium ``terminated``). A time-limit (``truncated``) end is not terminal: its final
  observation is an ordinary state whose successor was simply not recorded.
* Methods that need a' (CKIL, AVRIL) use only the tuples with ``has_next_action``; methods that
  bootstrap through s' (IQ-Learn, RCAL, ...) use every transition and mask with ``terminated``.

Subsampling keeps every k-th transition of each episode, each with its *true* successor
(s_{t+1}, a_{t+1}) from the full episode, as the EDM and IQ-Learn pipelines do. The offset is
0 (the references' choice) or drawn per episode from a seeded generator, which avoids aliasing
with a periodic expert.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ckil.data.episodes import Dataset
from ckil.errors import DataError

__all__ = ["Transitions", "subsample", "to_transitions"]


@dataclass(frozen=True, eq=False)
class Transitions:
    """Flat arrays of transitions, all of leading length ``n``.

    Attributes:
        states: ``(n, d)`` s_t.
        actions: ``(n,)`` a_t.
        next_states: ``(n, d)`` s_{t+1}.
        next_actions: ``(n,)`` a_{t+1}, or -1 where ``has_next_action`` is false.
        has_next_action: ``(n,)`` bool.
        terminated: ``(n,)`` bool, s_{t+1} is a true terminal state.
        episode: ``(n,)`` index of the source episode.
        timestep: ``(n,)`` t within the source episode.
        is_first: ``(n,)`` bool, t == 0 (s_t is an initial state).
        n_actions: size of the action space.
        env_id: Gymnasium id of the source dataset, if known (used only by rules that depend
            on the environment, such as the paper's bandwidth table).
    """

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    next_actions: np.ndarray
    has_next_action: np.ndarray
    terminated: np.ndarray
    episode: np.ndarray
    timestep: np.ndarray
    is_first: np.ndarray
    n_actions: int
    env_id: str | None = None

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.states.shape[1])

    def select(self, mask: np.ndarray) -> Transitions:
        """The transitions where ``mask`` (bool array or index array) selects."""
        return Transitions(
            self.states[mask],
            self.actions[mask],
            self.next_states[mask],
            self.next_actions[mask],
            self.has_next_action[mask],
            self.terminated[mask],
            self.episode[mask],
            self.timestep[mask],
            self.is_first[mask],
            self.n_actions,
            self.env_id,
        )

    @property
    def n_episodes(self) -> int:
        """Number of distinct source episodes (the paper's tau)."""
        return int(np.unique(self.episode).shape[0])

    def quadruples(self) -> Transitions:
        """Only the (s, a, s', a') tuples: transitions whose next action is known."""
        return self.select(self.has_next_action)


def to_transitions(
    dataset: Dataset,
    stride: int = 1,
    offset: int | str = 0,
    seed: int | np.random.Generator | None = None,
) -> Transitions:
    """Flatten ``dataset`` into transitions, keeping every ``stride``-th step of each episode.

    Args:
        stride: keep steps ``offset, offset + stride, ...`` of each episode (1 keeps all).
        offset: an int in ``[0, stride)`` applied to every episode, or ``"random"`` to draw
            one per episode from ``seed``.
        seed: required when ``offset == "random"``.
    """
    if int(stride) < 1:
        raise DataError(f"subsampling stride must be >= 1, got {stride}")
    stride = int(stride)
    rng = None
    if offset == "random":
        if seed is None:
            raise DataError("offset='random' needs a seed")
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    elif not isinstance(offset, int | np.integer) or not 0 <= int(offset) < stride:
        raise DataError(
            f"subsampling offset must be an int in [0, {stride}) or 'random', got {offset!r}"
        )
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("s", "a", "s2", "a2", "h", "d", "e", "t")}
    for i, ep in enumerate(dataset.episodes):
        T = len(ep)
        off = int(rng.integers(stride)) if rng is not None else int(offset)
        t = np.arange(off, T, stride)
        if t.size == 0:
            continue
        parts["s"].append(ep.observations[t])
        parts["a"].append(ep.actions[t])
        parts["s2"].append(ep.observations[t + 1])
        has = t < T - 1
        a2 = np.full(t.shape, -1, np.int64)
        a2[has] = ep.actions[t[has] + 1]
        parts["a2"].append(a2)
        parts["h"].append(has)
        parts["d"].append((t == T - 1) & ep.terminated)
        parts["e"].append(np.full(t.shape, i, np.int64))
        parts["t"].append(t)
    if not parts["a"]:
        raise DataError(f"subsampling with stride {stride} and offset {offset} kept no transitions")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return Transitions(
        states=cat["s"],
        actions=cat["a"],
        next_states=cat["s2"],
        next_actions=cat["a2"],
        has_next_action=cat["h"],
        terminated=cat["d"],
        episode=cat["e"],
        timestep=cat["t"],
        is_first=cat["t"] == 0,
        n_actions=dataset.n_actions,
        env_id=dataset.env_id,
    )


def subsample(
    dataset: Dataset, stride: int, offset: int | str = 0, seed: int | None = None
) -> Transitions:
    """Alias of :func:`to_transitions` that reads as the protocol step it is."""
    return to_transitions(dataset, stride=stride, offset=offset, seed=seed)
