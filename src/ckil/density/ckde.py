"""Conditional kernel density estimation of P-hat(s', a' | s, a) and T-hat(s' | s, a).

The estimators are the paper's equation (9). With data tuples ``l = 1..n`` of
(s_l, a_l, s'_l, a'_l)::

    W_il   = K2((s_i, a_i), (s_l, a_l)) / sum_l' K2((s_i, a_i), (s_l', a_l'))
    P-hat(s', a' | s_i, a_i) = sum_l K1((s', a'), (s'_l, a'_l)) W_il
    T-hat(s'     | s_i, a_i) = sum_l K3(s', s'_l) W_il

Balance statistics (docs/algebra.md, section 1). For balance points j = (s'_j, a'_j) and
conditioning points i = (s_i, a_i), both taken from the data::

    P_ji = P-hat(s'_j, a'_j | s_i, a_i),   T_ji = T-hat(s'_j | s_i, a_i)
    A_j = sum_i P_ji T_ji,   B_j = sum_i T_ji^2,   C_j = sum_i P_ji^2

so that ``sum_j sum_i (P_ji - pi_j T_ji)^2 = sum_j (B_j pi_j^2 - 2 A_j pi_j + C_j)``.

Balance points are either ``observed`` (j = each data tuple's (s'_l, a'_l)) or
``all_actions`` (j = each data s'_l paired with every action).

Backends
--------
``dense``
    Exact kernel sums in float64 torch, computed in blocks of at most ``max_block`` matrix
    entries, so memory is O(max_block) whatever n is (never an n x n x n array). Runs on
    ``device`` ("cpu", "cuda", or "auto" = cuda when available).
``neighbors``
    Truncated kernels on a k-d tree (scipy.spatial.cKDTree): a state kernel value below
    ``tol`` times its peak is set to 0, i.e. pairs farther apart than
    ``sqrt(2 h ln(1/tol))`` are dropped; everything else is exact. Kernel matrices are sparse
    and P, T = sparse products, so the cost is O(n k^2) for k neighbours. Effect of the
    truncation (measured against the dense result in the tests): every statistic moves by at
    most ~2 tol relative to its largest value, and B_j by ~4 tol pointwise; A_j for a point
    whose A_j is itself negligible can change more in relative terms.
``auto``
    ``neighbors`` when there are more than 2,000 tuples and 200 distinct next states of the
    data (a fixed-seed draw: the same choice on every call) have on average fewer than 5% of
    the data inside the widest truncation radius; else ``dense``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ckil.density.kernels import ProductKernel
from ckil.errors import CkilError, ConfigError, DataError

__all__ = ["BalanceStatistics", "ConditionalKDE", "default_h3"]

BACKENDS = ("auto", "dense", "neighbors")
#: above this many tuples ``auto`` warns when it picks the O(n^2) dense backend
DENSE_WARN_N = 50_000

logger = logging.getLogger("ckil.density")
BALANCE_POINTS = ("observed", "all_actions")


def default_h3(h1: float, state_dim: int, action_kernel: str) -> float:
    """The paper's ``h3 = h1^((m+1)/m)`` when the action is a Gaussian coordinate (it equalises
    |H1|^(-1/2) and |H3|^(-1/2)); ``h1`` for the indicator and Aitchison-Aitken kernels,
    whose action factor adds no dimension, so that P-hat / T-hat is a conditional distribution."""
    if action_kernel == "gaussian":
        return float(h1 ** ((state_dim + 1) / state_dim))
    return float(h1)


@dataclass(frozen=True, eq=False)
class BalanceStatistics:
    """Sufficient statistics of the balance loss.

    Attributes:
        unique_states: ``(n_s, d)`` the distinct balance states s'.
        state_index: ``(n_j,)`` row of ``unique_states`` for each balance point j.
        actions: ``(n_j,)`` a'_j.
        A, B, C: ``(n_j,)`` as in the module docstring.
        n_cond: number of conditioning points i.
        backend: the backend that computed them.
        nnz: stored kernel entries (neighbors backend) or n_j * n_i (dense).
    """

    unique_states: np.ndarray
    state_index: np.ndarray
    actions: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    n_cond: int
    backend: str
    nnz: int = 0

    @property
    def pi_star(self) -> np.ndarray:
        """The per-point unconstrained optimum A_j / B_j (NaN where B_j = 0)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.B > 0, self.A / np.where(self.B > 0, self.B, 1.0), np.nan)

    def check_finite(self) -> None:
        for name in ("A", "B", "C"):
            v = getattr(self, name)
            if not np.all(np.isfinite(v)):
                raise CkilError(
                    f"CKDE statistic {name} is not finite (inf/NaN in {int((~np.isfinite(v)).sum())} of "
                    f"{v.size} points): the kernel normalising constants overflow float64; use a "
                    "larger bandwidth or normalize_kernels=False"
                )


def _sqdist_t(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances between rows (torch), clamped at 0."""
    d = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * (x @ y.T)
    return d.clamp_min_(0.0)


class ConditionalKDE:
    """Conditional KDE of P-hat and T-hat (equation (9)), scikit-learn style.

    Args:
        h1: bandwidth (variance, see :mod:`ckil.density.kernels`) of K1 on (s', a').
        h2: bandwidth of K2 on (s, a); default ``h1``.
        h3: bandwidth of K3 on s'; default :func:`default_h3`.
        action_kernel: ``gaussian``, ``indicator`` or ``aitchison_aitken``.
        normalize: keep the Gaussian normalising constants.
        aa_lambda: smoothing of the Aitchison-Aitken kernel.
        backend: ``auto``, ``dense`` or ``neighbors``.
        tol: truncation tolerance of the neighbors backend (relative to the kernel peak).
        device: torch device of the dense backend (``cpu``, ``cuda``, ``auto``).
        max_block: largest number of entries of any block matrix of the dense backend.
        max_neighbors: neighbors backend only: keep at most this many nearest neighbours per
            point (inside the tol radius). ``None`` keeps all. When the cap binds, ``truncation_``
            records the fraction of rows it cut and an upper bound on any dropped kernel value
            relative to the peak.

    ``fit`` stores the data; learned attributes end in ``_``.
    """

    def __init__(
        self,
        h1: float,
        h2: float | None = None,
        h3: float | None = None,
        *,
        action_kernel: str = "indicator",
        normalize: bool = True,
        aa_lambda: float = 0.1,
        backend: str = "auto",
        tol: float = 1e-12,
        device: str = "cpu",
        max_block: int = 1 << 22,
        max_neighbors: int | None = None,
    ) -> None:
        self.h1 = h1
        self.h2 = h2
        self.h3 = h3
        self.action_kernel = action_kernel
        self.normalize = normalize
        self.aa_lambda = aa_lambda
        self.backend = backend
        self.tol = tol
        self.device = device
        self.max_block = max_block
        self.max_neighbors = max_neighbors
        self.truncation_: dict[str, Any] = {}

    # ------------------------------------------------------------------- fit
    def fit(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        next_states: np.ndarray,
        next_actions: np.ndarray,
        n_actions: int | None = None,
    ) -> ConditionalKDE:
        s = np.asarray(states, np.float64)
        s2 = np.asarray(next_states, np.float64)
        a = np.asarray(actions, np.int64).reshape(-1)
        a2 = np.asarray(next_actions, np.int64).reshape(-1)
        if s.ndim != 2 or s2.shape != s.shape:
            raise DataError(
                f"states and next_states must both be (n, d); got {s.shape} and {s2.shape}"
            )
        n = s.shape[0]
        if n == 0:
            raise DataError("ConditionalKDE.fit needs at least one (s, a, s', a') tuple")
        if a.shape[0] != n or a2.shape[0] != n:
            raise DataError(
                f"length mismatch: {n} states, {a.shape[0]} actions, {a2.shape[0]} next actions"
            )
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(s2))):
            raise DataError("states contain NaN or inf")
        if np.any(a2 < 0):
            raise DataError("next_actions contain -1: pass only tuples whose next action is known")
        if self.backend not in BACKENDS:
            raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if not 0 < self.tol < 1:
            raise ConfigError(f"tol must be in (0, 1), got {self.tol}")
        c = int(n_actions) if n_actions is not None else int(max(a.max(), a2.max())) + 1
        m = s.shape[1]
        h1 = _positive("h1", self.h1)
        h2 = _positive("h2", self.h2 if self.h2 is not None else h1)
        h3 = _positive(
            "h3", self.h3 if self.h3 is not None else default_h3(h1, m, self.action_kernel)
        )
        kw = dict(state_dim=m, n_actions=c, normalize=self.normalize, aa_lambda=self.aa_lambda)
        self.k1_ = ProductKernel(h1, action=self.action_kernel, **kw)  # type: ignore[arg-type]
        self.k2_ = ProductKernel(h2, action=self.action_kernel, **kw)  # type: ignore[arg-type]
        self.k3_ = ProductKernel(h3, action=None, **kw)  # type: ignore[arg-type]
        self.h1_, self.h2_, self.h3_ = h1, h2, h3
        self.states_, self.actions_, self.next_states_, self.next_actions_ = s, a, s2, a2
        self.n_actions_ = c
        self.n_ = n
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "n_"):
            raise CkilError("ConditionalKDE is not fitted yet; call fit first")

    # ------------------------------------------------------------- pointwise
    def _log_w_rows(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """log W for query rows (q, n), numpy, dense."""
        d = _sqdist_np(s, self.states_)
        lk = self.k2_.log_state(d) + self.k2_.log_action(a[:, None], self.actions_[None, :])
        mx = lk.max(axis=1, keepdims=True)
        if not np.all(np.isfinite(mx)):
            raise CkilError(
                "a query (s, a) has zero kernel weight on every data tuple (its action never occurs)"
            )
        return lk - (mx + np.log(np.exp(lk - mx).sum(axis=1, keepdims=True)))

    def _log_density(self, s: Any, a: Any, s_next: Any, a_next: Any | None) -> np.ndarray:
        """log T-hat (``a_next`` None) or log P-hat at each query row, dense, in row blocks."""
        self._check_fitted()
        s, s_next = np.atleast_2d(s).astype(np.float64), np.atleast_2d(s_next).astype(np.float64)
        a = np.asarray(a, np.int64).reshape(-1)
        k = self.k3_ if a_next is None else self.k1_
        out = np.empty(s.shape[0])
        step = max(1, self.max_block // max(self.n_, 1))
        for b in range(0, s.shape[0], step):
            sl = slice(b, b + step)
            lk = k.log_const + k.log_state(_sqdist_np(s_next[sl], self.next_states_))
            if a_next is not None:
                lk = lk + k.log_action(
                    np.asarray(a_next, np.int64).reshape(-1)[sl][:, None],
                    self.next_actions_[None, :],
                )
            out[sl] = _logsumexp(self._log_w_rows(s[sl], a[sl]) + lk, axis=1)
        return out

    def transition_density(self, s: np.ndarray, a: np.ndarray, s_next: np.ndarray) -> np.ndarray:
        """T-hat(s_next_q | s_q, a_q) for each query row q."""
        return np.exp(self._log_density(s, a, s_next, None))

    def log_transition_density(
        self, s: np.ndarray, a: np.ndarray, s_next: np.ndarray
    ) -> np.ndarray:
        """log T-hat, computed in log space (finite even where T-hat underflows)."""
        return self._log_density(s, a, s_next, None)

    def joint_density(
        self, s: np.ndarray, a: np.ndarray, s_next: np.ndarray, a_next: np.ndarray
    ) -> np.ndarray:
        """P-hat(s_next_q, a_next_q | s_q, a_q) for each query row q."""
        return np.exp(self._log_density(s, a, s_next, a_next))

    # ----------------------------------------------------------- statistics
    def choose_backend(self) -> str:
        self._check_fitted()
        if self.backend != "auto":
            return str(self.backend)
        if self.n_ <= 2000:
            return "dense"
        from scipy.spatial import cKDTree

        r = max(k.truncation_radius(self.tol) for k in (self.k1_, self.k2_, self.k3_))
        rng = np.random.default_rng(0)
        idx = rng.choice(self.n_, size=min(200, self.n_), replace=False)
        counts = cKDTree(self.next_states_).query_ball_point(
            self.next_states_[idx], r, return_length=True
        )
        if float(np.mean(counts)) < 0.05 * self.n_:
            return "neighbors"
        if self.n_ > DENSE_WARN_N:
            logger.warning(
                "ckde: the kernels reach %.0f%% of the %d tuples, so the statistics are computed "
                "densely (%.2g kernel pairs, O(n^2); at this size this can take hours). "
                "backend='neighbors' with max_neighbors bounds the cost, with truncation.",
                100 * float(np.mean(counts)) / self.n_,
                self.n_,
                float(self.n_) ** 2,
            )
        return "dense"

    def balance_statistics(self, balance_points: str = "observed") -> BalanceStatistics:
        """A, B, C over the fitted tuples (balance points from their (s', a'), conditioning
        points their (s, a)). Checks that every statistic is finite."""
        self._check_fitted()
        if balance_points not in BALANCE_POINTS:
            raise ConfigError(
                f"balance_points must be one of {', '.join(BALANCE_POINTS)}, got {balance_points!r}"
            )
        backend = self.choose_backend()
        stats = (
            self._stats_dense(balance_points)
            if backend == "dense"
            else self._stats_neighbors(balance_points)
        )
        stats.check_finite()
        return stats

    def _balance_layout(self, balance_points: str) -> tuple[np.ndarray, np.ndarray]:
        """(state_index, actions) of the balance points."""
        n, c = self.n_, self.n_actions_
        if balance_points == "observed":
            return np.arange(n), self.next_actions_.copy()
        return np.repeat(np.arange(n), c), np.tile(np.arange(c), n)

    def _torch_device(self) -> torch.device:
        dev = self.device
        if dev == "auto":
            dev = "cuda" if torch.cuda.is_available() else "cpu"
        if str(dev).startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"device {dev!r} requested but no CUDA device is available")
        return torch.device(dev)

    def _stats_dense(self, balance_points: str) -> BalanceStatistics:
        """Dense kernel sums with one matrix product per block pair.

        The action factor of K1 depends only on (a'_j, a'_l), so with the data sorted by a'
        (columns L_b = tuples whose next action is b) and the state factor S1 = exp(-d/2h1):

            Q_b = S1[:, L_b] W[:, L_b]^T,   P_a = c1 sum_b F[a, b] Q_b,   F = action factors

        which costs one n_j x n x n_i product for every action kernel and balance layout. When
        h3 = h1 the state factors coincide and T = c3 sum_b Q_b is free; otherwise T = K3 W^T
        is a second product.
        """
        dev = self._torch_device()
        f64 = torch.float64
        n, c = self.n_, self.n_actions_
        order = np.argsort(self.next_actions_, kind="stable")  # data columns grouped by a'
        counts = np.bincount(self.next_actions_, minlength=c)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        S = torch.as_tensor(self.states_[order], dtype=f64, device=dev)
        S2 = torch.as_tensor(self.next_states_[order], dtype=f64, device=dev)
        act = torch.as_tensor(self.actions_[order], device=dev)
        cond_S = torch.as_tensor(self.states_, dtype=f64, device=dev)
        cond_a = torch.as_tensor(self.actions_, device=dev)
        bal_S = torch.as_tensor(self.next_states_, dtype=f64, device=dev)
        la2 = torch.as_tensor(self.k2_.log_action_table(), dtype=f64, device=dev)
        F = torch.as_tensor(np.exp(self.k1_.log_action_table()), dtype=f64, device=dev)  # F[a, b]
        with np.errstate(
            over="ignore"
        ):  # an overflowing constant gives inf, reported by check_finite
            c1, c3 = float(np.exp(self.k1_.log_const)), float(np.exp(self.k3_.log_const))
        same_state_kernel = self.k1_.h == self.k3_.h
        step = max(1, self.max_block // max(n, 1))

        def w_block(i0: int) -> torch.Tensor:
            lk = (
                -0.5 * _sqdist_t(cond_S[i0 : i0 + step], S) / self.k2_.h
                + la2[cond_a[i0 : i0 + step]][:, act]
            )
            return torch.softmax(lk, dim=1)

        w_cache = w_block(0) if step >= n else None
        all_actions = balance_points == "all_actions"
        A = torch.zeros((n, c), dtype=f64, device=dev)
        C = torch.zeros((n, c), dtype=f64, device=dev)
        B = torch.zeros(n, dtype=f64, device=dev)
        for j0 in range(0, n, step):
            sl = slice(j0, j0 + step)
            d = _sqdist_t(bal_S[sl], S2)
            s1 = torch.exp(-0.5 * d / self.k1_.h)
            k3 = None if same_state_kernel else torch.exp(-0.5 * d / self.k3_.h)
            del d
            for i0 in range(0, n, step):
                w = w_cache if w_cache is not None else w_block(i0)
                Q = torch.stack(
                    [
                        s1[:, bounds[b] : bounds[b + 1]] @ w[:, bounds[b] : bounds[b + 1]].T
                        for b in range(c)
                    ]
                )
                T = c3 * (Q.sum(0) if k3 is None else k3 @ w.T)
                P = c1 * torch.einsum("ab,bji->aji", F, Q)  # P[a] for every balance action a
                B[sl] += (T * T).sum(1)
                A[sl] += (P * T[None]).sum(2).T
                C[sl] += (P * P).sum(2).T
        idx, acts = self._balance_layout(balance_points)
        A_np, C_np = A.cpu().numpy(), C.cpu().numpy()
        if all_actions:
            A_j, C_j = A_np.reshape(-1), C_np.reshape(-1)
        else:
            A_j, C_j = A_np[np.arange(n), acts], C_np[np.arange(n), acts]
        Bj = B.cpu().numpy()[idx]
        return BalanceStatistics(
            self.next_states_,
            idx,
            acts,
            A_j,
            Bj,
            C_j,
            n,
            "dense",
            n * n * (c if all_actions else 1),
        )

    def _pairs(self, x: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, squared distance) of the pairs of rows of ``x`` within ``radius`` (the
        point itself included); with ``max_neighbors``, only each row's nearest that many."""
        from scipy.spatial import cKDTree

        # Indices are int32 (scipy's sparse matrices store int32 below 2^31 entries anyway):
        # at 10^6 points and 128 neighbours each index array is 0.5 GB instead of 1 GB.
        itype = np.int32 if x.shape[0] < 2**31 else np.int64
        tree = cKDTree(x)
        if self.max_neighbors is None or self.max_neighbors >= self.n_:
            res = tree.sparse_distance_matrix(tree, radius, output_type="ndarray")
            return (
                res["i"].astype(itype),
                res["j"].astype(itype),
                res["v"].astype(np.float64) ** 2,
            )
        k = int(self.max_neighbors)
        # The query uses the caller's thread budget (torch's, which ckil bench sets per worker).
        dist, idx = tree.query(
            x, k=k, distance_upper_bound=radius, workers=max(1, torch.get_num_threads())
        )
        ok = np.isfinite(dist)
        rows = np.broadcast_to(np.arange(x.shape[0], dtype=itype)[:, None], dist.shape)
        capped = ok[:, -1]  # the k-th neighbour is inside the radius: the cap, not tol, truncated
        if capped.any():
            self.truncation_["rows_capped"] = max(
                self.truncation_.get("rows_capped", 0.0), float(capped.mean())
            )
            # A dropped value is below the k-th neighbour's, exp(-d_k^2 / 2h) = tol^(d_k^2 / r^2).
            worst = float(self.tol ** (dist[capped, -1].min() ** 2 / radius**2))
            self.truncation_["max_dropped_relative"] = max(
                self.truncation_.get("max_dropped_relative", 0.0), worst
            )
        idx = idx.astype(itype, copy=False)
        d2 = dist[ok]
        d2 **= 2
        return rows[ok], idx[ok], d2

    def _stats_neighbors(self, balance_points: str) -> BalanceStatistics:
        """Sparse kernel sums, with the same action-partition algebra as the dense backend,
        in blocks of balance rows so that memory stays bounded."""
        from scipy import sparse

        n, c = self.n_, self.n_actions_
        self.truncation_ = {"tol": self.tol, "max_neighbors": self.max_neighbors}
        # W: conditioning (s_i, a_i) against data (s_l, a_l), truncated in the state factor.
        r, col, d2 = self._pairs(self.states_, self.k2_.truncation_radius(self.tol))
        lk = self.k2_.log_state(d2) + self.k2_.log_action(self.actions_[r], self.actions_[col])
        del d2
        keep = np.isfinite(lk)
        r, col, lk = r[keep], col[keep], lk[keep]
        row_max = np.full(n, -np.inf)
        np.maximum.at(row_max, r, lk)
        wv = np.exp(lk - row_max[r])
        row_sum = np.bincount(r, weights=wv, minlength=n)
        wv /= row_sum[r]
        WT = sparse.csr_matrix((wv, (col, r)), shape=(n, n))  # W^T: data l x cond i
        del r, col, lk, keep, wv  # the pair arrays are ~3 GB at 10^6 points
        # State factors between balance states s'_j and data s'_l (one pair set per bandwidth).
        with np.errstate(over="ignore"):
            c1, c3 = float(np.exp(self.k1_.log_const)), float(np.exp(self.k3_.log_const))
        r1, c1i, d1 = self._pairs(self.next_states_, self.k1_.truncation_radius(self.tol))
        S1 = sparse.csr_matrix((np.exp(self.k1_.log_state(d1)), (r1, c1i)), shape=(n, n))
        del r1, c1i, d1
        same = self.k1_.h == self.k3_.h
        K3 = None
        if not same:
            r3, c3i, d3 = self._pairs(self.next_states_, self.k3_.truncation_radius(self.tol))
            K3 = sparse.csr_matrix((np.exp(self.k3_.log_state(d3)), (r3, c3i)), shape=(n, n))
            del r3, c3i, d3
        F = np.exp(self.k1_.log_action_table())  # F[a, b]
        masks = [sparse.diags((self.next_actions_ == b).astype(np.float64)) for b in range(c)]
        S1_parts = [(S1 @ m).tocsr() for m in masks]  # columns l with a'_l = b
        nnz = WT.nnz + S1.nnz + (K3.nnz if K3 is not None else 0)
        del S1  # its parts hold every entry
        A = np.zeros((n, c))
        C = np.zeros((n, c))
        B = np.zeros(n)
        block = 256
        for j0 in range(0, n, block):
            rows = slice(j0, min(j0 + block, n))
            Q = [(part[rows] @ WT).tocsr() for part in S1_parts]
            T = (sum(Q[1:], Q[0]) * c3) if same else (K3[rows] @ WT).tocsr() * c3  # type: ignore[index]
            B[rows] = np.asarray(T.multiply(T).sum(axis=1)).reshape(-1)
            for a in range(c):
                P = sum(
                    (Q[b] * (c1 * F[a, b]) for b in range(c) if F[a, b] > 0),
                    sparse.csr_matrix(T.shape),
                )
                A[rows, a] = np.asarray(P.multiply(T).sum(axis=1)).reshape(-1)
                C[rows, a] = np.asarray(P.multiply(P).sum(axis=1)).reshape(-1)
            nnz += T.nnz
        idx, acts = self._balance_layout(balance_points)
        if balance_points == "observed":
            A_j, C_j = A[np.arange(n), acts], C[np.arange(n), acts]
        else:
            A_j, C_j = A.reshape(-1), C.reshape(-1)
        return BalanceStatistics(
            self.next_states_, idx, acts, A_j, B[idx], C_j, n, "neighbors", int(nnz)
        )


def _positive(name: str, v: Any) -> float:
    if (
        isinstance(v, bool)
        or not isinstance(v, int | float | np.number)
        or not math.isfinite(float(v))
        or float(v) <= 0
    ):
        raise ConfigError(f"bandwidth {name} must be a positive number, got {v!r}")
    return float(v)


def _sqdist_np(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    d = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * (x @ y.T)
    return np.maximum(d, 0.0)


def _logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    mx = np.max(x, axis=axis, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore"):
        return np.squeeze(mx, axis) + np.log(np.exp(x - mx).sum(axis=axis))
