"""Uniform grid discretisation of a box state space (the paper's 15 x 15 MountainCar)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ckil.errors import DataError

__all__ = ["GridDiscretizer", "mountaincar_grid"]


@dataclass(frozen=True)
class GridDiscretizer:
    """Map observations in a box to cell indices of a uniform grid.

    ``low`` and ``high`` are the box corners; ``bins`` the number of cells per dimension.
    Observations outside the box go to the nearest edge cell. The index is row-major:
    ``index = sum_k cell_k * prod(bins[k+1:])``.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    bins: tuple[int, ...]

    def __post_init__(self) -> None:
        if not (len(self.low) == len(self.high) == len(self.bins)):
            raise DataError("GridDiscretizer: low, high and bins must have the same length")
        if any(b < 1 for b in self.bins):
            raise DataError("GridDiscretizer: bins must be >= 1")
        if any(h <= lo for lo, h in zip(self.low, self.high)):
            raise DataError("GridDiscretizer: high must exceed low in every dimension")

    @property
    def n_states(self) -> int:
        return int(np.prod(self.bins))

    def cells(self, obs: np.ndarray) -> np.ndarray:
        """``(n, k)`` integer cell coordinates of ``(n, k)`` observations."""
        obs = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        if obs.shape[1] != len(self.bins):
            raise DataError(
                f"GridDiscretizer expects {len(self.bins)}-dimensional observations, got {obs.shape[1]}"
            )
        lo, hi, b = np.array(self.low), np.array(self.high), np.array(self.bins)
        c = np.floor((obs - lo) / (hi - lo) * b).astype(np.int64)
        return np.clip(c, 0, b - 1)

    def index(self, obs: np.ndarray) -> np.ndarray:
        """``(n,)`` flat state indices in ``[0, n_states)``."""
        c = self.cells(obs)
        return np.ravel_multi_index(tuple(c.T), self.bins)

    def to_dict(self) -> dict[str, list[float] | list[int]]:
        return {"low": list(self.low), "high": list(self.high), "bins": list(self.bins)}


def mountaincar_grid(bins: int = 15) -> GridDiscretizer:
    """MountainCar-v0's (position, velocity) box split into ``bins x bins`` cells."""
    return GridDiscretizer((-1.2, -0.07), (0.6, 0.07), (bins, bins))
