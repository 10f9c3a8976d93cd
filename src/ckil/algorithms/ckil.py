"""Conditional Kernel Imitation Learning (CKIL), continuous states, discrete actions.

The paper's Algorithm 1. Expert data -> (s, a, s', a') tuples (only steps whose next action
is known: the last step of every episode has no a' and is left out). Conditional KDE
(equation (9), :mod:`ckil.density`) estimates P-hat(s', a' | s, a) and T-hat(s' | s, a), and a
softmax policy pi_theta is trained to satisfy the Markov balance equation
P = pi * T (equation (7)) by minimising the sample objective of Algorithm 1, step 6
(equation (6); equation (8) is its integral form)::

    L(theta) = sum_j sum_i ( P_ji - pi_theta(a'_j | s'_j) T_ji )^2
               + lam * sum_{s'} sum_{a'} pi_theta(a' | s') log pi_theta(a' | s')

with P_ji = P-hat(s'_j, a'_j | s_i, a_i) and T_ji = T-hat(s'_j | s_i, a_i). The balance term
is quadratic in pi_j, ``sum_j B_j pi_j^2 - 2 A_j pi_j + C_j`` (A_j = sum_i P_ji T_ji,
B_j = sum_i T_ji^2, C_j = sum_i P_ji^2; see docs/algebra.md, section 1), so:

``mode = "exact"``
    A, B, C are computed once from kernel sums over the *whole* dataset; every gradient
    step then costs one policy forward pass over the balance states.
``mode = "minibatch"``
    Algorithm 1 exactly as printed: each step samples ``batch_size`` tuples, runs CKDE on
    that batch alone (data, conditioning and balance points are all the batch) and takes one
    gradient step on its objective.

Open choices of the paper (docs/algebra.md, section 2), each a config option:

``standardize``
    z-score states with the data's mean and std before the kernels (and as the policy's
    input normalisation). The paper uses raw states. A zero-variance state dimension is
    kept with std 1, so it adds nothing to any kernel distance (a warning is logged).
``action_kernel``
    ``gaussian`` (the action index as a Gaussian coordinate: the literal reading),
    ``indicator``, or ``aitchison_aitken`` (with ``aa_lambda``).
``balance_points``
    ``observed`` (j = each observed (s', a')) or ``all_actions`` (j = each observed s' with
    every action).
``normalize_kernels``
    keep or drop the Gaussian normalising constants.
``backend`` / ``tol`` / ``max_neighbors``
    how the kernel sums are computed (:mod:`ckil.density.ckde`): dense and exact, or
    truncated on a k-d tree at relative kernel value ``tol`` and at most ``max_neighbors``
    nearest neighbours per point (default 128, which bounds time and memory on large, dense
    data; ``log.info["truncation"]`` reports whether and how much the cap cut).
``bandwidth``
    ``paper`` (Table 1, by environment and tau: the value comes in as ``h1``, passed by the
    benchmark profile, since an algorithm knows no environment ids),
    ``scott`` / ``silverman`` (rules of thumb for the states the estimator sees),
    ``cv`` (held-out log-likelihood of T-hat over a grid), or ``auto`` (``cv`` in exact mode
    with at least 50 tuples, else ``scott``). ``h1``/``h2``/``h3`` override any rule and are
    not scaled. In minibatch mode the rules use the batch size as n.
``bandwidth_reading``
    how the paper's h is read: ``variance`` (H = h I, the diagonal of H; default) or ``std``
    (H = h^2 I, h the kernel's standard deviation). Both are literal readings of "H = h I" with
    "h the bandwidth". ``std`` squares Table 1's h1 and explicit h1/h2/h3 before the kernels;
    the default h3 rule h3 = h1^((m+1)/m) then holds in either reading. Rules of thumb and
    cross-validation compute variances themselves, so ``std`` is refused with them.
``bandwidth_scale`` / ``scale_grid`` / ``validation_fraction``
    the rule's h1 is multiplied by ``bandwidth_scale``. The rules pick the bandwidth that is
    best for *estimating T-hat*, not for the policy learnt from the balance equation, so by
    default (``bandwidth_scale = 0``) the scale is chosen from the demonstrations alone:
    :func:`select_bandwidth_scale` holds out a ``validation_fraction`` of the demonstration
    episodes (with a single episode: its last ``validation_fraction`` of steps), fits CKIL
    with each scale of ``scale_grid`` on the rest, and keeps the scale whose policy has the
    lowest held-out Brier score on the expert's actions (ties go to the larger scale, i.e.
    the smoother estimate); CKIL is then refitted on all the data with it. No environment
    and no return is used; the selection is deterministic given ``seed``. A positive
    ``bandwidth_scale`` is used as given (the paper presets: 1.0; before this rule existed
    the default was 0.1, chosen on evaluation returns).
``loss_weighting``
    ``sum`` (equation (6) literally: sums over j, i and the balance states), ``mean``
    (equation (8) with empirical probability measures mu and nu: the balance term averaged
    over i and j, the entropy term averaged over balance states), or ``normalized`` (each
    balance point weighted by 1/B_j, i.e. mean_j (pi_j - A_j/B_j)^2, so dense regions do not
    dominate).

Defaults of the paper (Appendix F): policy MLP 64-32 ReLU + softmax, Adam lr 0.01,
lam = 0.001. Unstated in the paper and chosen here: 2,000 updates; ``batch_size`` 64 (the
baselines' batch size): in minibatch mode the tuples of each CKDE batch, in exact mode the
balance points of each update, their statistics having been computed over the whole dataset
(``batch_size = 0`` uses every balance point in every update). Exact mode takes them in passes
over a random permutation of the balance points drawn from the run's torch generator (each
update a block of ``batch_size`` distinct points; a fresh permutation after every pass), so
that a run's draws are the same whether it trains alone or batched with others
(:meth:`Learner.fit_many`).
Readout: argmax of the policy (deterministic evaluation).

With the default ``bandwidth_scale = 0`` the candidate fits of :func:`select_bandwidth_scale`
(one per scale of ``scale_grid``, of every run of a :meth:`Learner.fit_many`) train together
in one batched model before the final fits.

Before the first gradient step the range of the per-point optimum A_j / B_j is logged
(``log.info["pi_star"]``): values far from [0, 1] mean the estimator is mis-scaled
(the literal Gaussian action coordinate gives about 0.40 at data points with two actions).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Hashable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from ckil.algorithms.base import Learner, RunConfig, TrainingLog, obs_stats, option
from ckil.algorithms.engine import Batch, MLPRuns, Runs, StackedMLP, Stage, adam
from ckil.data.transitions import Transitions
from ckil.density.bandwidth import rule_of_thumb, select_bandwidth_cv
from ckil.density.ckde import BalanceStatistics, ConditionalKDE
from ckil.errors import CkilError, ConfigError, DataError
from ckil.policies import MLPPolicy

logger = logging.getLogger("ckil")

BANDWIDTH_RULES = ("auto", "paper", "scott", "silverman", "cv")


@dataclass(frozen=True)
class CKILConfig(RunConfig):
    mode: str = option(
        "exact",
        "exact (kernel sums over the whole dataset) or minibatch (Algorithm 1 as printed)",
        choices=("exact", "minibatch"),
    )
    standardize: bool = option(True, "z-score states before the kernels and the policy")
    action_kernel: str = option(
        "indicator",
        "kernel on the discrete action",
        choices=("gaussian", "indicator", "aitchison_aitken"),
    )
    aa_lambda: float = option(
        0.1, "smoothing of the aitchison_aitken action kernel", low=0, high=1, low_open=True
    )
    balance_points: str = option(
        "all_actions", "which (s', a') enter the balance term", choices=("observed", "all_actions")
    )
    normalize_kernels: bool = option(True, "keep the Gaussian kernels' normalising constants")
    bandwidth: str = option("auto", "bandwidth rule for h1", choices=BANDWIDTH_RULES)
    bandwidth_reading: str = option(
        "variance",
        "h is the variance (H = h I) or the standard deviation (H = h^2 I) of the kernels",
        choices=("variance", "std"),
    )
    bandwidth_scale: float = option(
        0.0,
        "multiplier on the rule's h1 (not on an explicit h1); 0 = choose it on held-out "
        "demonstration episodes",
        low=0,
    )
    scale_grid: tuple[float, ...] = option(
        (1.0, 0.3, 0.1, 0.03, 0.01), "bandwidth_scale 0: the scales tried"
    )
    validation_fraction: float = option(
        0.2,
        "bandwidth_scale 0: fraction of the episodes (of one episode's steps) held out",
        low=0,
        high=0.5,
        low_open=True,
    )
    h1: float | None = option(None, "bandwidth (variance) of K1 on (s', a'); overrides the rule")
    h2: float | None = option(None, "bandwidth of K2 on (s, a); default h1")
    h3: float | None = option(
        None, "bandwidth of K3 on s'; default h1^((m+1)/m) for the gaussian action kernel, else h1"
    )
    loss_weighting: str = option(
        "mean", "weighting of the objective", choices=("sum", "mean", "normalized")
    )
    lam: float = option(1e-3, "entropy regularisation lambda", low=0)
    lr: float = option(1e-2, "Adam learning rate", low=0, low_open=True)
    hidden: tuple[int, ...] = option((64, 32), "hidden layer sizes of the policy MLP")
    activation: str = option("relu", "hidden activation", choices=("relu", "elu", "tanh"))
    steps: int = option(2000, "number of gradient updates", low=1)
    batch_size: int = option(
        64,
        "minibatch mode: tuples per CKDE batch; exact mode: balance points per update (0 = all)",
        low=0,
    )
    backend: str = option("auto", "kernel-sum backend", choices=("auto", "dense", "neighbors"))
    tol: float = option(
        1e-12, "truncation tolerance of the neighbors backend", low=0, high=1, low_open=True
    )
    max_neighbors: int = option(
        128,
        "neighbors backend: at most this many nearest neighbours per point (0 = all within tol)",
        low=0,
    )
    device: str = option("cpu", "torch device of the dense backend (cpu, cuda, auto)")

    def check(self) -> None:
        for name in ("h1", "h2", "h3"):
            v = getattr(self, name)
            if v is None:
                continue
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not math.isfinite(v)
                or v <= 0
            ):
                raise ConfigError(f"ckil: option '{name}' must be a positive bandwidth, got {v!r}")
        grid = self.scale_grid
        if not grid or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0
            for v in grid
        ):
            raise ConfigError(
                f"ckil: option 'scale_grid' must be a non-empty list of positive numbers, got {grid!r}"
            )
        if self.bandwidth_reading == "std" and self.h1 is None and self.bandwidth not in ("paper",):
            raise ConfigError(
                "ckil: bandwidth_reading 'std' applies to the paper's Table 1 or an explicit h1; "
                f"the {self.bandwidth!r} rule already returns a variance"
            )
        if self.mode == "minibatch" and self.batch_size < 2:
            raise ConfigError("ckil: minibatch mode needs batch_size >= 2")


# The literal reading of the paper: Algorithm 1 as printed, raw states, the action index as
# a Gaussian coordinate, constants kept, observed (s', a') only, Table 1 bandwidths, eq. (6)'s sums.
PAPER_PRESET: dict[str, Any] = {
    "mode": "minibatch",
    "standardize": False,
    "action_kernel": "gaussian",
    "balance_points": "observed",
    "normalize_kernels": True,
    "bandwidth": "paper",
    "bandwidth_reading": "variance",
    "bandwidth_scale": 1.0,
    "loss_weighting": "sum",
    "batch_size": 64,
}

# The paper's h3 = h1^((m+1)/m) exists to cancel the |H|^(-1/2) factors of K1 and K3, so
# dropping the normalising constants altogether is just as literal a reading as keeping them
# (kept, P-hat / T-hat is about (2 pi)^(-1/2) at data points; dropped, about 1). Either can
# be combined with h read as a standard deviation (H = h^2 I).
PRESETS: dict[str, dict[str, Any]] = {
    "paper": PAPER_PRESET,
    "paper_unnormalized": {**PAPER_PRESET, "normalize_kernels": False},
    "paper_sd": {**PAPER_PRESET, "bandwidth_reading": "std"},
    "paper_sd_unnormalized": {
        **PAPER_PRESET,
        "bandwidth_reading": "std",
        "normalize_kernels": False,
    },
}


@dataclass
class _TorchStats:
    """Balance points in torch: for each point j its state row (``state_index``, into the
    ``probs`` that :func:`balance_loss` receives), its action and A_j, B_j, C_j.

    With a leading run axis (``(R, n_j)``) the runs may hold different numbers of points and
    states: ``n_points`` (``(R,)``) counts each run's points (padding points carry
    A = B = C = 0, so they add nothing) and ``state_weight`` (``(R, n_s)``, 0 or 1) marks the
    state rows that count in the entropy term once each (padding and repeated rows are 0).
    ``None`` means every point and every state row counts."""

    state_index: Tensor
    actions: Tensor
    A: Tensor
    B: Tensor
    C: Tensor
    n_points: Tensor | None = None
    state_weight: Tensor | None = None


def balance_loss(
    probs: Tensor, stats: _TorchStats, weighting: str, lam: float, n_cond: Any
) -> tuple[Tensor, Tensor]:
    """(balance term, entropy term) of the objective for policy probabilities ``probs``
    (``(n_states, c)``, or ``(R, n_states, c)`` for R runs at once) at the state rows that
    ``stats`` indexes, with ``n_cond`` conditioning points (a number or ``(R,)``).

    Balance term: ``sum_j B_j pi_j^2 - 2 A_j pi_j + C_j`` (``sum``), that divided by
    ``n_j * n_cond`` (``mean``), or ``mean_j (B_j pi_j^2 - 2 A_j pi_j + C_j) / B_j``
    (``normalized``, points with B_j = 0 weighted 0). Entropy term: ``lam`` times the sum
    (``sum``) or the mean (otherwise) of ``sum_a pi log pi`` over the balance states."""
    c = probs.shape[-1]
    pi = torch.gather(probs.flatten(-2), -1, stats.state_index * c + stats.actions)
    quad = stats.B * pi * pi - 2.0 * stats.A * pi + stats.C
    plogp = (probs * torch.log(probs.clamp_min(1e-30))).sum(-1)
    n_j: Any = quad.shape[-1] if stats.n_points is None else stats.n_points
    n_s: Any = plogp.shape[-1]
    if stats.state_weight is not None:
        plogp = plogp * stats.state_weight
        n_s = stats.state_weight.sum(-1)
    if weighting == "sum":
        return quad.sum(-1), lam * plogp.sum(-1)
    if weighting == "mean":
        return quad.sum(-1) / (n_j * n_cond), lam * plogp.sum(-1) / n_s
    safe_b = torch.where(stats.B > 0, stats.B, torch.ones_like(stats.B))
    w = torch.where(stats.B > 0, 1.0 / safe_b, torch.zeros_like(stats.B))
    return (w * quad).sum(-1) / n_j, lam * plogp.sum(-1) / n_s


def _padded(rows: Sequence[np.ndarray | Tensor], width: int, dtype: torch.dtype) -> Tensor:
    """Per-run 1-d (or 2-d) arrays stacked on a run axis, zero-padded to ``width`` rows."""
    first = torch.as_tensor(rows[0])
    out = torch.zeros((len(rows), width, *first.shape[1:]), dtype=dtype)
    for r, x in enumerate(rows):
        out[r, : len(x)] = torch.as_tensor(x, dtype=dtype)
    return out


class _BalancePoints:
    """The balance points of R runs (their statistics), stacked and padded on a run axis,
    and the draw of each update's points.

    With ``0 < batch_size`` below a run's number of points n, the run's updates take its
    points in passes: each pass is a fresh random permutation of the n points (from the
    run's own torch generator, so the same draw whether the run trains alone or with
    others), cut into ``n // batch_size`` consecutive blocks of ``batch_size``, one block per
    update (so every update's points are a uniform random subset without replacement, and
    no point repeats within a pass; the ``n mod batch_size`` left over are skipped in that
    pass). A run with at most ``batch_size`` points (or ``batch_size = 0``) uses all of them
    in every update and draws nothing."""

    def __init__(self, stats: Sequence[BalanceStatistics], batch_size: int, weighting: str) -> None:
        orders = [np.argsort(st.state_index, kind="stable") for st in stats]  # by state
        self.n = [int(st.A.shape[0]) for st in stats]
        width, n_states = max(self.n), max(int(st.unique_states.shape[0]) for st in stats)
        self.state_index = _padded(
            [st.state_index[o] for st, o in zip(stats, orders, strict=True)], width, torch.long
        )
        self.actions = _padded(
            [st.actions[o] for st, o in zip(stats, orders, strict=True)], width, torch.long
        )
        # A, B, C side by side (one gather per update); padding points have A = B = C = 0
        self.abc = _padded(
            [np.stack([st.A[o], st.B[o], st.C[o]], 1) for st, o in zip(stats, orders, strict=True)],
            width,
            torch.float64,
        )
        self.states = _padded([st.unique_states for st in stats], n_states, torch.float32)
        self.n_cond = torch.tensor([float(st.n_cond) for st in stats], dtype=torch.float64)
        self.drawn = [0 < batch_size < n for n in self.n]
        self.k = [batch_size if d else n for d, n in zip(self.drawn, self.n, strict=True)]
        self.scale = torch.tensor(
            [
                n / k if d and weighting == "sum" else 1.0
                for n, k, d in zip(self.n, self.k, self.drawn, strict=True)
            ],
            dtype=torch.float64,
        )
        rows = torch.arange(n_states)
        counts = torch.tensor([st.unique_states.shape[0] for st in stats])
        a, b, c = self.abc.unbind(-1)
        self.full = _TorchStats(
            self.state_index,
            self.actions,
            a,
            b,
            c,
            torch.tensor(self.n, dtype=torch.float64),
            (rows[None] < counts[:, None]).double(),
        )
        if any(self.drawn):
            self.width = max(self.k)
            # Each run's current permutation; a run that takes all its points keeps the
            # identity (its positions past n are padding points).
            self.perm = torch.arange(width).repeat(len(stats), 1)
            self.blocks = [n // k for n, k in zip(self.n, self.k, strict=True)]
            self.pos = [b if d else 0 for b, d in zip(self.blocks, self.drawn, strict=True)]
            self.valid = torch.arange(self.width)[None] < torch.tensor(self.k)[:, None]
            self.n_drawn = torch.tensor(self.k, dtype=torch.float64)
            self.cols = torch.arange(self.width)
            self.flat_states = self.states.reshape(-1, self.states.shape[-1])
            self.flat_abc = self.abc.reshape(-1, 3)
            self.state_base = (torch.arange(len(stats)) * n_states)[:, None]
            self.point_base = (torch.arange(len(stats)) * width)[:, None]

    def draw(self, generators: Sequence[torch.Generator]) -> tuple[Tensor, _TorchStats]:
        """This update's points: network inputs ``(R, K, d)`` and their statistics."""
        if not any(self.drawn):
            return self.states, self.full
        offsets = []
        for r, g in enumerate(generators):
            if self.drawn[r]:
                if self.pos[r] == self.blocks[r]:  # a new pass
                    self.perm[r, : self.n[r]] = torch.randperm(self.n[r], generator=g)
                    self.pos[r] = 0
                offsets.append(self.pos[r] * self.k[r])
                self.pos[r] += 1
            else:
                offsets.append(0)
        idx = self.perm.gather(1, torch.tensor(offsets)[:, None] + self.cols)
        idx = idx.sort(dim=1).values  # ascending: the points of one state are adjacent
        si = self.state_index.gather(1, idx)
        first = torch.ones_like(self.valid)
        first[:, 1:] = si[:, 1:] != si[:, :-1]
        # each point's state and statistics, by flat row indices (index_select is cheap)
        x = self.flat_states.index_select(0, (si + self.state_base).flatten())
        x = x.view(*si.shape, -1)
        abc = self.flat_abc.index_select(0, (idx + self.point_base).flatten())
        a, b, c = abc.view(*idx.shape, 3).unbind(-1)
        stats = _TorchStats(
            self.cols.expand(len(self.n), -1),
            self.actions.gather(1, idx),
            a,
            b,
            c,
            self.n_drawn,
            (first & self.valid).double(),
        )
        return x, stats


@dataclass
class _Run:
    """One run's kernel-coordinate tuples and bandwidths (minibatch mode refits CKDE on them
    at every update)."""

    z: Transitions
    bw: dict[str, Any]
    first: bool = True


@dataclass
class CKILState:
    net: StackedMLP
    opt: torch.optim.Optimizer
    mlp: MLPRuns
    runs: Runs
    per_run: list[_Run]
    cfg: CKILConfig
    points: _BalancePoints | None = None


class CKIL(Learner[CKILConfig, CKILState]):
    name = "ckil"
    Config = CKILConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = PRESETS
    batchable = True

    # ---------------------------------------------------------- standardise
    def standardized(
        self, q: Transitions, cfg: CKILConfig | None = None
    ) -> tuple[Transitions, np.ndarray, np.ndarray]:
        """The tuples in kernel coordinates (z-scored states when ``standardize``), with the
        mean and std used."""
        if (cfg or self.config).standardize:
            both = np.concatenate([q.states, q.next_states])
            mean, std = obs_stats(both)
            flat = np.flatnonzero(both.std(axis=0) <= 1e-8)
            if flat.size:
                logger.warning(
                    "ckil: state dimension(s) %s have zero variance; they add nothing to kernel distances",
                    flat.tolist(),
                )
        else:
            mean, std = np.zeros(q.obs_dim), np.ones(q.obs_dim)
        z = dataclasses.replace(
            q, states=(q.states - mean) / std, next_states=(q.next_states - mean) / std
        )
        return z, mean, std

    # -------------------------------------------------------------- bandwidth
    def _bandwidths(
        self, z: Transitions, n_est: int, scale: float, cfg: CKILConfig | None = None
    ) -> dict[str, Any]:
        """h1, h2, h3 (variances) and how h1 was chosen."""
        c: CKILConfig = cfg or self.config
        m = z.obs_dim
        rule = c.bandwidth
        if rule == "auto":
            rule = "cv" if n_est >= 50 and c.mode == "exact" else "scott"
        if c.h1 is not None:
            h1 = float(c.h1)
            source = "paper Table 1 (h1 option)" if rule == "paper" else "h1 option"
        elif rule == "paper":
            raise ConfigError(
                "ckil: bandwidth 'paper' is the paper's Table 1 value for the data's environment "
                "and tau, passed as h1 (the benchmark profiles pass it with the override table "
                "'paper_table1_h1'; outside one, set h1 = ckil.density.bandwidth.paper_h1(env_id, tau))"
            )
        elif rule in ("scott", "silverman"):
            h1, source = rule_of_thumb(n_est, m, rule), f"{rule} rule (n={n_est}, m={m})"
        else:
            h1, details = select_bandwidth_cv(
                z.states,
                z.actions,
                z.next_states,
                z.next_actions,
                n_actions=z.n_actions,
                action_kernel=c.action_kernel,
                normalize=c.normalize_kernels,
                seed=c.seed,
            )
            source = f"likelihood cross-validation {details}"
        h2, h3 = c.h2, c.h3
        if c.bandwidth_reading == "std":
            h1, source = h1 * h1, f"({source}) squared: h read as a standard deviation"
            h2 = None if h2 is None else h2 * h2
            h3 = None if h3 is None else h3 * h3
        if c.h1 is None:
            h1 *= scale
        return {"h1": h1, "h2": h2, "h3": h3, "scale": scale, "source": source}

    def _kde(self, bw: dict[str, Any], c: CKILConfig) -> ConditionalKDE:
        return ConditionalKDE(
            bw["h1"],
            bw["h2"],
            bw["h3"],
            action_kernel=c.action_kernel,
            normalize=c.normalize_kernels,
            aa_lambda=c.aa_lambda,
            backend=c.backend,
            tol=c.tol,
            device=c.device,
            max_neighbors=c.max_neighbors or None,
        )

    # ------------------------------------------------------------------- fit
    def group_key(self, data: Transitions, cfg: CKILConfig) -> Hashable:
        return cfg.mode  # runs differ in their balance points; each run's loss is its own

    def init_state(self, data: Sequence[Transitions], cfg: CKILConfig, runs: Runs) -> CKILState:
        zs, norms = [], []
        for d in data:
            q = d.quadruples()
            if len(q) == 0:
                raise DataError(
                    "ckil: the data holds no (s, a, s', a') tuple (every episode has length 1, "
                    "or subsampling kept only last steps); CKIL needs a next action for each tuple"
                )
            z, mean, std = self.standardized(q, cfg)
            zs.append(z)
            norms.append((mean, std))
        scales = [cfg.bandwidth_scale] * len(zs)
        if cfg.bandwidth_scale == 0 and cfg.h1 is None:
            done = [log.info.get("scale_selection") for log in runs.logs]
            if all(isinstance(d, dict) and "chosen" in d for d in done):
                # a resumed training (its logs restored from a checkpoint): chosen before
                scales = [float(d["chosen"]) for d in done if isinstance(d, dict)]
            else:
                chosen = select_bandwidth_scales(cfg, data, runs.seeds)
                for r, (scale, selection) in enumerate(chosen):
                    scales[r] = scale
                    runs.logs[r].info["scale_selection"] = selection
        bws = []
        for r, z in enumerate(zs):
            rc = dataclasses.replace(cfg, seed=runs.seeds[r])  # this run's seed
            n_est = len(z) if cfg.mode == "exact" else min(cfg.batch_size, len(z))
            bw = self._bandwidths(z, n_est, scales[r], rc)
            runs.logs[r].info.update({"bandwidth": bw, "n_tuples": len(z), "mode": cfg.mode})
            logger.info("ckil: %d tuples, h1=%.4g from %s", len(z), bw["h1"], bw["source"])
            bws.append(bw)
        stats = None
        if cfg.mode == "exact":
            stats = [
                self._exact_stats(z, bw, cfg, log)
                for z, bw, log in zip(zs, bws, runs.logs, strict=True)
            ]
        return self._state(zs, norms, bws, stats, cfg, runs)

    def _exact_stats(
        self, z: Transitions, bw: dict[str, Any], cfg: CKILConfig, log: TrainingLog
    ) -> BalanceStatistics:
        """Exact mode's balance statistics of one run, from kernel sums over all its tuples."""
        kde = self._kde(bw, cfg).fit(
            z.states, z.actions, z.next_states, z.next_actions, z.n_actions
        )
        st = kde.balance_statistics(cfg.balance_points)
        log.info.update(
            {
                "backend": st.backend,
                "nnz": st.nnz,
                "h2": kde.h2_,
                "h3": kde.h3_,
                "truncation": kde.truncation_,
            }
        )
        self._report_pi_star(st, log)
        return st

    def _state(
        self,
        zs: Sequence[Transitions],
        norms: Sequence[tuple[np.ndarray, np.ndarray]],
        bws: Sequence[dict[str, Any]],
        stats: Sequence[BalanceStatistics] | None,
        cfg: CKILConfig,
        runs: Runs,
    ) -> CKILState:
        """Policy networks (initialised per run), optimiser and balance points of the runs."""
        q0 = zs[0]
        net = StackedMLP.build(runs, q0.obs_dim, q0.n_actions, cfg.hidden, cfg.activation)
        mlp = MLPRuns(
            net,
            q0.obs_dim,
            q0.n_actions,
            tuple(cfg.hidden),
            cfg.activation,
            [torch.as_tensor(m, dtype=torch.float32) for m, _ in norms],
            [torch.as_tensor(s, dtype=torch.float32) for _, s in norms],
        )
        opt = adam(net.parameters(), lr=cfg.lr)
        points = None
        if stats is not None:
            points = _BalancePoints(stats, cfg.batch_size, cfg.loss_weighting)
        per_run = [_Run(z, bw) for z, bw in zip(zs, bws, strict=True)]
        return CKILState(net, opt, mlp, runs, per_run, cfg, points)

    def _minibatch_points(self, state: CKILState) -> _BalancePoints:
        """Minibatch mode: each run's CKDE on ``batch_size`` of its tuples drawn (with
        replacement, from its numpy generator) for this update; all its balance points."""
        c, runs = state.cfg, state.runs
        stats = []
        for run, rng, log in zip(state.per_run, runs.rngs, runs.logs, strict=True):
            z = run.z
            idx = rng.integers(0, len(z), size=min(int(c.batch_size), len(z)))
            kde = self._kde(run.bw, c).fit(
                z.states[idx], z.actions[idx], z.next_states[idx], z.next_actions[idx], z.n_actions
            )
            kde.backend = "dense"
            st = kde.balance_statistics(c.balance_points)
            if run.first:
                self._report_pi_star(st, log)
                log.info.update({"h2": kde.h2_, "h3": kde.h3_})
                run.first = False
            stats.append(st)
        return _BalancePoints(stats, 0, c.loss_weighting)

    def update(self, state: CKILState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One gradient step of every run on its balance points (the engine passes no batch:
        each run draws its own points, in exact mode from its precomputed statistics)."""
        c = state.cfg
        points = state.points if state.points is not None else self._minibatch_points(state)
        x, stats = points.draw(state.runs.generators)
        probs = torch.softmax(state.net(x), dim=-1).double()
        bal, ent = balance_loss(probs, stats, c.loss_weighting, c.lam, points.n_cond)
        loss = points.scale * bal + ent
        state.opt.zero_grad()
        loss.sum().backward()
        state.opt.step()
        return {"loss": loss, "balance": bal, "entropy_term": ent}

    def stages(self, state: CKILState, cfg: CKILConfig) -> Iterator[Stage[CKILState]]:
        yield Stage("train", cfg.steps, self.update)

    def policies(self, state: CKILState, cfg: CKILConfig) -> list[MLPPolicy]:
        return state.mlp.policies()

    @staticmethod
    def _report_pi_star(stats: BalanceStatistics, log: TrainingLog) -> None:
        ps = stats.pi_star
        ok = ps[np.isfinite(ps)]
        if ok.size == 0:
            raise DataError(
                "ckil: every B_j is zero: T-hat vanishes at all balance points (bandwidth far too small)"
            )
        q = np.quantile(ok, [0.0, 0.05, 0.5, 0.95, 1.0])
        info = {
            "min": float(q[0]),
            "p5": float(q[1]),
            "median": float(q[2]),
            "p95": float(q[3]),
            "max": float(q[4]),
            "zero_B": int((~np.isfinite(ps)).sum()),
        }
        log.info["pi_star"] = info
        logger.info(
            "ckil: per-point optimum A/B: min %.3g, 5%% %.3g, median %.3g, 95%% %.3g, max %.3g",
            q[0],
            q[1],
            q[2],
            q[3],
            q[4],
        )


def validation_split(
    data: Transitions, fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) boolean masks over ``data``'s transitions, by whole episodes.

    ``round(fraction * E)`` episodes (at least one) drawn with ``seed`` are held out; with a
    single episode the held-out part is its last ``fraction`` of steps (a contiguous block,
    so that no held-out state sits between two training states of the same trajectory)."""
    episodes = np.unique(data.episode)
    if episodes.size >= 2:
        n_val = min(episodes.size - 1, max(1, round(fraction * episodes.size)))
        held = np.random.default_rng(seed).permutation(episodes)[:n_val]
        val = np.isin(data.episode, held)
    else:
        t = data.timestep
        cut = np.quantile(t, 1.0 - fraction)
        val = t > cut
    return ~val, val


def select_bandwidth_scale(config: CKILConfig, data: Transitions) -> tuple[float, dict[str, Any]]:
    """Choose the multiplier of the rule's h1 from the demonstrations alone.

    Fits CKIL (``config`` with h1 fixed to the rule's h1 on the training part times the
    scale) for each scale of
    ``config.scale_grid`` on the training part of :func:`validation_split` and scores each
    policy on the held-out transitions by the Brier score
    ``mean_s sum_a (pi(a | s) - 1[a = a_E(s)])^2`` (a proper scoring rule, bounded, and the
    loss family CKIL itself minimises). Returns the best scale (the first, i.e. largest, on
    ties) and the details. Uses no environment; deterministic given ``config.seed``.
    Too little data to split (fewer than 2 tuples with a next action on either side)
    falls back to the first scale of the grid, and says so.

    The candidate fits train in one batched model (:func:`select_bandwidth_scales`)."""
    return select_bandwidth_scales(config, [data], [config.seed])[0]


@dataclass
class _Candidate:
    run: int
    seed: int
    z: Transitions
    norm: tuple[np.ndarray, np.ndarray]
    bw: dict[str, Any]
    stats: BalanceStatistics | None = None


def select_bandwidth_scales(
    config: CKILConfig, datasets: Sequence[Transitions], seeds: Sequence[int]
) -> list[tuple[float, dict[str, Any]]]:
    """:func:`select_bandwidth_scale` of R runs at once (run r: ``datasets[r]``, seed
    ``seeds[r]``): the candidate fits of every run and scale train together, in one batched
    model, each equal to its own fit up to float rounding. A candidate whose statistics
    fail (e.g. T-hat vanishing everywhere at a tiny scale) scores inf; if the batched
    training fails, the candidates are refitted one by one so that only the failing ones
    score inf."""
    grid = sorted({float(v) for v in config.scale_grid}, reverse=True)
    base_cfg = dataclasses.replace(config, bandwidth_scale=1.0)
    learner = CKIL(base_cfg)
    out: list[tuple[float, dict[str, Any]]] = []
    infos, evals, candidates = [], [], []
    for r, (data, seed) in enumerate(zip(datasets, seeds, strict=True)):
        rc = dataclasses.replace(base_cfg, seed=int(seed))
        train, val = validation_split(data, rc.validation_fraction, rc.seed)
        q_train = data.select(train).quadruples()
        info: dict[str, Any] = {
            "grid": grid,
            "n_train": int(train.sum()),
            "n_validation": int(val.sum()),
            "score": "brier",
        }
        infos.append(info)
        evals.append((data.states[val], data.actions[val]))
        if len(q_train) < 2 or val.sum() < 1 or len(data.select(val).quadruples()) < 1:
            info.update({"chosen": grid[0], "fallback": "too little data to hold any out"})
            continue
        # The rule's h1 (e.g. cross-validation of T-hat) for the training part, computed once.
        z, mean, std = learner.standardized(q_train, rc)
        n_est = len(z) if config.mode == "exact" else min(config.batch_size, len(z))
        base = learner._bandwidths(z, n_est, 1.0, rc)
        info["h1_rule"] = base["h1"]
        for scale in grid:
            bw = {
                "h1": base["h1"] * scale,
                "h2": base["h2"],
                "h3": base["h3"],
                "scale": 1.0,
                "source": "h1 option",
            }
            candidates.append(_Candidate(r, int(seed), z, (mean, std), bw))
    ok = []
    for cand in candidates:
        try:
            if config.mode == "exact":
                cand.stats = learner._exact_stats(cand.z, cand.bw, config, TrainingLog())
            ok.append(cand)
        except CkilError as err:
            logger.info("ckil: scale h1=%.3g failed on the training split: %s", cand.bw["h1"], err)
    policies: dict[int, MLPPolicy] = {}
    try:
        policies = dict(zip(map(id, ok), _fit_candidates(learner, ok, config), strict=True))
    except CkilError:
        for cand in ok:  # find which ones fail
            try:
                policies[id(cand)] = _fit_candidates(learner, [cand], config)[0]
            except CkilError as err:
                logger.info(
                    "ckil: scale h1=%.3g failed on the training split: %s", cand.bw["h1"], err
                )
    for r, info in enumerate(infos):
        if "fallback" in info:
            out.append((grid[0], info))
            continue
        xs, ys = evals[r]
        onehot = np.eye(datasets[r].n_actions)[ys]
        briers, logliks = [], []
        for cand in (c for c in candidates if c.run == r):
            policy = policies.get(id(cand))
            if policy is None:
                briers.append(math.inf)
                logliks.append(-math.inf)
                continue
            p = np.asarray(policy.action_probabilities(xs), np.float64)
            briers.append(float(((p - onehot) ** 2).sum(axis=1).mean()))
            logliks.append(float(np.log(np.maximum(p[np.arange(len(ys)), ys], 1e-12)).mean()))
        best = int(np.argmin(briers))  # argmin returns the first minimum: the larger scale
        info.update({"brier": briers, "loglik": logliks, "chosen": grid[best]})
        logger.info(
            "ckil: bandwidth scale %.3g chosen on held-out episodes (Brier %s)", grid[best], briers
        )
        out.append((grid[best], info))
    return out


def _fit_candidates(learner: CKIL, cands: Sequence[_Candidate], cfg: CKILConfig) -> list[MLPPolicy]:
    """Train the candidate fits of the scale selection in one batched model."""
    from ckil.algorithms.engine import run_stages

    if not cands:
        return []
    runs = Runs(tuple(c.seed for c in cands))
    stats = [c.stats for c in cands if c.stats is not None] if cfg.mode == "exact" else None
    state = learner._state(
        [c.z for c in cands], [c.norm for c in cands], [c.bw for c in cands], stats, cfg, runs
    )
    run_stages(learner.name, learner.stages(state, cfg), state, runs, log_every=cfg.log_every)
    return learner.policies(state, cfg)
