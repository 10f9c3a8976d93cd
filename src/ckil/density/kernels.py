"""Product kernels on (state, discrete action) pairs, in log space.

Conventions (the paper's equation (4) with H = h I):

* A Gaussian kernel on ``m`` state coordinates with bandwidth matrix ``H = h I`` is
  ``K_H(x) = |H|^{-1/2} K(H^{-1/2} x) = (2 pi h)^{-m/2} exp(-|x|^2 / (2 h))``.
  So ``h`` is a *variance*: the kernel's standard deviation is ``sqrt(h)``.
* The action factor is one of

  ``gaussian``
      the action index is one more Gaussian coordinate with the same ``h`` (the paper's
      literal reading: the kernel on (s', a') is a Gaussian in m + 1 dimensions);
  ``indicator``
      ``1[a = a_l]``; it makes P-hat / T-hat a proper conditional distribution of a';
  ``aitchison_aitken``
      ``1 - lam`` if ``a = a_l`` else ``lam / (c - 1)`` for ``c`` actions (Aitchison & Aitken
      1976, as in Li & Racine's mixed kernels); it sums to one over actions.

* ``normalize=False`` drops the ``(2 pi h)^{-k/2}`` constants (open choice 4 of docs/algebra.md). The
  indicator and Aitchison-Aitken factors carry no constant either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ckil.errors import ConfigError

ACTION_KERNELS = ("gaussian", "indicator", "aitchison_aitken")

__all__ = ["ACTION_KERNELS", "ProductKernel"]


@dataclass(frozen=True)
class ProductKernel:
    """Gaussian state kernel (variance ``h``) times an optional action kernel.

    ``action`` is one of :data:`ACTION_KERNELS` or ``None`` (a state-only kernel, as for T-hat's
    K3 on s').
    """

    h: float
    state_dim: int
    action: str | None = "indicator"
    n_actions: int = 2
    normalize: bool = True
    aa_lambda: float = 0.1

    def __post_init__(self) -> None:
        if not (isinstance(self.h, int | float) and math.isfinite(self.h) and self.h > 0):
            raise ConfigError(f"bandwidth must be a positive number, got {self.h!r}")
        if self.action is not None and self.action not in ACTION_KERNELS:
            raise ConfigError(
                f"action kernel must be one of {', '.join(ACTION_KERNELS)}, got {self.action!r}"
            )
        if self.action == "aitchison_aitken" and not 0 < self.aa_lambda < 1:
            raise ConfigError(f"aitchison_aitken lambda must be in (0, 1), got {self.aa_lambda}")

    # ---------------------------------------------------------------- constants
    @property
    def log_const(self) -> float:
        """log of the normalising constant of the whole product kernel."""
        if not self.normalize:
            return 0.0
        k = self.state_dim + (1 if self.action == "gaussian" else 0)
        return -0.5 * k * math.log(2 * math.pi * self.h)

    def truncation_radius(self, tol: float) -> float:
        """Distance beyond which the state factor is below ``tol`` times its peak."""
        return math.sqrt(2.0 * self.h * math.log(1.0 / tol))

    # -------------------------------------------------------------- log values
    def log_state(self, sq_dist: np.ndarray) -> np.ndarray:
        """log of the state factor (without constant) from squared distances."""
        return -0.5 * sq_dist / self.h

    def log_action(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """log of the action factor between broadcastable integer arrays ``a`` and ``b``."""
        if self.action is None:
            return np.zeros(np.broadcast_shapes(np.shape(a), np.shape(b)))
        diff = np.asarray(a, np.float64) - np.asarray(b, np.float64)
        if self.action == "gaussian":
            return -0.5 * diff**2 / self.h
        same = diff == 0
        if self.action == "indicator":
            return np.where(same, 0.0, -np.inf)
        lam = self.aa_lambda
        other = lam / max(self.n_actions - 1, 1)
        return np.where(same, math.log(1 - lam), math.log(other))

    def log_action_table(self) -> np.ndarray:
        """``(c, c)`` table of the log action factor between every pair of actions."""
        a = np.arange(self.n_actions)
        return self.log_action(a[:, None], a[None, :])
