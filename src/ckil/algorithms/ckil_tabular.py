"""Discrete-state CKIL (the paper's Appendix C) and tabular BC on the same grid.

States are discretised by a uniform grid (:class:`ckil.envs.GridDiscretizer`): the data's
bounding box (``grid="data"``, the default) or the paper's MountainCar box over (position,
velocity) (``grid="mountaincar"``, which the benchmark profiles set for MountainCar-v0; the
algorithm itself knows no environment ids). The estimators are counting
measures, equation (15)::

    T-hat(s' | s, a)     = eta(s, a, s')     / eta(s, a)
    P-hat(s', a' | s, a) = eta(s, a, s', a') / eta(s, a)

and both are uniform where eta(s, a) = 0 (:class:`CountingEstimator`). The objective is the
sample form of the balance loss, as in continuous CKIL: conditioning points i are the data's
(s, a) tuples (mu = their empirical distribution, so unvisited (s, a), where the estimators
are uniform, carry no weight), balance points are every visited next cell s' with every
action a' (ν = visited s' x all actions)::

    L = sum_{s', a'} [ B_{s'} pi(a'|s')^2 - 2 A_{s'a'} pi(a'|s') ] + lam sum_{s'} sum_{a'} pi log pi
    A_{s'a'} = sum_{(s,a)} eta(s,a) P-hat(s',a'|s,a) T-hat(s'|s,a),   B_{s'} = sum_{(s,a)} eta(s,a) T-hat(s'|s,a)^2

The policy is a table of logits per cell with a softmax, trained by full-batch gradient
descent with learning rate 0.5 and lam = 0.001 (Appendix F), 500 steps (unstated in the
paper). ``loss_weighting`` is ``sum`` (the literal sums above; the ``paper`` preset),
``mean`` (divided by the number of terms) or ``normalized`` (each cell's terms divided by
B_{s'}, the default). Measured (``ckil bench --profile mountaincar_tabular``; docs/results/mountaincar/): with ``sum`` the
gradient of a cell scales with its visit count, lr 0.5 saturates the softmax in cells where
the expert's action is mixed, and the KL to the expert *rises* again from tau = 3 to 15;
``normalized`` makes every cell's step O(1) and the KL falls monotonically with tau. Cells that never occur as a next state
keep zero logits: the policy is uniform there.

Tabular BC (``bc_tabular``) is the same logit table trained by the same optimiser on the
summed cross-entropy of the data's (cell, action) pairs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ckil.algorithms.base import Learner, RunConfig, option
from ckil.algorithms.engine import Batch, Runs, Stage
from ckil.data.transitions import Transitions
from ckil.envs.grid import GridDiscretizer, mountaincar_grid
from ckil.errors import ConfigError, DataError
from ckil.policies import TabularPolicy

__all__ = ["BCTabular", "CKILTabular", "CountingEstimator"]


class CountingEstimator:
    """Counts eta over (cell, action, next cell, next action) tuples; equation (15)."""

    def __init__(self, n_states: int, n_actions: int) -> None:
        self.n_states = int(n_states)
        self.n_actions = int(n_actions)

    def fit(
        self, s: np.ndarray, a: np.ndarray, s2: np.ndarray, a2: np.ndarray
    ) -> CountingEstimator:
        S, C = self.n_states, self.n_actions
        self.eta_sa_ = np.bincount(s * C + a, minlength=S * C).reshape(S, C).astype(np.float64)
        self.eta_sas_ = (
            np.bincount((s * C + a) * S + s2, minlength=S * C * S)
            .reshape(S, C, S)
            .astype(np.float64)
        )
        self.eta_sasa_ = (
            np.bincount(((s * C + a) * S + s2) * C + a2, minlength=S * C * S * C)
            .reshape(S, C, S, C)
            .astype(np.float64)
        )
        return self

    def transition(self) -> np.ndarray:
        """T-hat[s, a, s'] with the uniform fallback where eta(s, a) = 0."""
        den = self.eta_sa_[:, :, None]
        return np.where(den > 0, self.eta_sas_ / np.maximum(den, 1), 1.0 / self.n_states)

    def joint(self) -> np.ndarray:
        """P-hat[s, a, s', a'] with the uniform fallback where eta(s, a) = 0."""
        den = self.eta_sa_[:, :, None, None]
        return np.where(
            den > 0, self.eta_sasa_ / np.maximum(den, 1), 1.0 / (self.n_states * self.n_actions)
        )

    def balance_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """A[s', a'] and B[s'] summed over the data's (s, a) tuples (weights eta(s, a))."""
        w = self.eta_sa_
        T, P = self.transition(), self.joint()
        A = np.einsum("sa,sax,saxb->xb", w, T, P)
        B = np.einsum("sa,sax->x", w, T * T)
        return A, B


def _grid(cfg: CKILTabularConfig | BCTabularConfig, data: Transitions) -> GridDiscretizer:
    if cfg.grid == "mountaincar":
        if data.obs_dim != 2:
            raise DataError(
                f"grid 'mountaincar' needs 2-dimensional observations, got {data.obs_dim}"
            )
        return mountaincar_grid(cfg.bins)
    lo = np.minimum(data.states.min(0), data.next_states.min(0))
    hi = np.maximum(data.states.max(0), data.next_states.max(0))
    hi = np.where(hi > lo, hi, lo + 1.0)
    if (cfg.bins**data.obs_dim * data.n_actions) ** 2 > 5 * 10**7:
        raise ConfigError(
            f"grid of {cfg.bins}^{data.obs_dim} cells is too large for counting estimators; use fewer bins"
        )
    return GridDiscretizer(tuple(lo.tolist()), tuple(hi.tolist()), (cfg.bins,) * data.obs_dim)


@dataclass(frozen=True)
class CKILTabularConfig(RunConfig):
    grid: str = option(
        "data",
        "state grid: data (the data's bounding box) or mountaincar (the paper's MountainCar box)",
        choices=("mountaincar", "data"),
    )
    bins: int = option(15, "grid cells per state dimension", low=1)
    lr: float = option(0.5, "gradient-descent learning rate", low=0, low_open=True)
    lam: float = option(1e-3, "entropy regularisation lambda", low=0)
    steps: int = option(500, "number of full-batch gradient steps", low=1)
    loss_weighting: str = option(
        "normalized", "weighting of the objective", choices=("sum", "mean", "normalized")
    )
    log_every: int = option(50, "log every this many steps", low=1)
    seed: int = option(0, "seed (the method itself is deterministic)", low=0)


@dataclass
class TabularState:
    """A logit table per grid cell, its optimiser, and (CKIL) the balance statistics."""

    grid: GridDiscretizer
    logits: Tensor
    opt: torch.optim.Optimizer
    cells: Tensor | None = None  # BC: the data's cells and actions
    acts: Tensor | None = None
    vis: Tensor | None = None  # CKIL: visited next cells, their weights and A, B
    w: Tensor | None = None
    A: Tensor | None = None
    B: Tensor | None = None
    lam: float = 0.0


def _one_run(data: Sequence[Transitions], name: str) -> Transitions:
    if len(data) != 1:
        raise ValueError(f"{name} trains one run at a time (it is deterministic)")
    return data[0]


class CKILTabular(Learner[CKILTabularConfig, TabularState]):
    name = "ckil_tabular"
    Config = CKILTabularConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"loss_weighting": "sum"}}

    def init_state(
        self, data: Sequence[Transitions], cfg: CKILTabularConfig, runs: Runs
    ) -> TabularState:
        q = _one_run(data, self.name).quadruples()
        if len(q) == 0:
            raise DataError("ckil_tabular: the data holds no (s, a, s', a') tuple")
        grid = _grid(cfg, data[0])
        S, C = grid.n_states, data[0].n_actions
        est = CountingEstimator(S, C).fit(
            grid.index(q.states), q.actions, grid.index(q.next_states), q.next_actions
        )
        A_np, B_np = est.balance_statistics()
        visited = np.flatnonzero(est.eta_sas_.sum(axis=(0, 1)) > 0)
        A = torch.as_tensor(A_np[visited])
        B = torch.as_tensor(B_np[visited])
        if cfg.loss_weighting == "normalized":
            w = 1.0 / B
        elif cfg.loss_weighting == "mean":
            w = torch.full_like(B, 1.0 / (visited.size * C * len(q)))
        else:
            w = torch.ones_like(B)
        logits = torch.zeros((S, C), dtype=torch.float64, requires_grad=True)
        runs.logs[0].info.update({"visited_next_cells": int(visited.size), "n_tuples": len(q)})
        return TabularState(
            grid,
            logits,
            torch.optim.SGD([logits], lr=cfg.lr),
            vis=torch.as_tensor(visited),
            w=w,
            A=A,
            B=B,
            lam=cfg.lam,
        )

    def stages(self, state: TabularState, cfg: CKILTabularConfig) -> Any:
        yield Stage("train", cfg.steps, self.update)

    def update(self, state: TabularState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One full-batch gradient step on the balance objective."""
        assert state.vis is not None and state.w is not None
        assert state.A is not None and state.B is not None
        pi = torch.softmax(state.logits[state.vis], dim=1)
        balance = (state.w[:, None] * (state.B[:, None] * pi * pi - 2 * state.A * pi)).sum()
        entropy = state.lam * (pi * torch.log(pi.clamp_min(1e-30))).sum()
        loss = balance + entropy
        state.opt.zero_grad()
        loss.backward()
        state.opt.step()
        return {"loss": loss[None], "balance": balance[None], "entropy_term": entropy[None]}

    def policies(self, state: TabularState, cfg: CKILTabularConfig) -> list[TabularPolicy]:
        return [TabularPolicy(torch.softmax(state.logits.detach(), dim=1).numpy(), state.grid)]


@dataclass(frozen=True)
class BCTabularConfig(RunConfig):
    grid: str = option(
        "data",
        "state grid: data or mountaincar (as for ckil_tabular)",
        choices=("mountaincar", "data"),
    )
    bins: int = option(15, "grid cells per state dimension", low=1)
    lr: float = option(0.5, "gradient-descent learning rate", low=0, low_open=True)
    steps: int = option(500, "number of full-batch gradient steps", low=1)
    log_every: int = option(50, "log every this many steps", low=1)
    seed: int = option(0, "seed (the method itself is deterministic)", low=0)


class BCTabular(Learner[BCTabularConfig, TabularState]):
    name = "bc_tabular"
    Config = BCTabularConfig

    def init_state(
        self, data: Sequence[Transitions], cfg: BCTabularConfig, runs: Runs
    ) -> TabularState:
        d = _one_run(data, self.name)
        grid = _grid(cfg, d)
        logits = torch.zeros((grid.n_states, d.n_actions), dtype=torch.float64, requires_grad=True)
        return TabularState(
            grid,
            logits,
            torch.optim.SGD([logits], lr=cfg.lr),
            cells=torch.as_tensor(grid.index(d.states)),
            acts=torch.as_tensor(d.actions),
        )

    def stages(self, state: TabularState, cfg: BCTabularConfig) -> Any:
        yield Stage("train", cfg.steps, self.update)

    def update(self, state: TabularState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One full-batch gradient step on the summed cross-entropy."""
        assert state.cells is not None and state.acts is not None
        loss = F.cross_entropy(state.logits[state.cells], state.acts, reduction="sum")
        state.opt.zero_grad()
        loss.backward()
        state.opt.step()
        return {"loss": loss[None]}

    def policies(self, state: TabularState, cfg: BCTabularConfig) -> list[TabularPolicy]:
        return [TabularPolicy(torch.softmax(state.logits.detach(), dim=1).numpy(), state.grid)]
