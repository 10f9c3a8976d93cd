"""Behavioural cloning (BC), configured as the paper's Appendix G does.

Loss: cross-entropy of softmax(f(s)) against the expert action a, over minibatches of
expert (s, a) pairs drawn uniformly with replacement.

Defaults (Appendix G): MLP 2 x 64 ELU, Adam lr 1e-3, batch 64, 10,000 updates.
Deviation: observations are standardised with the training data's mean and std
(``normalize_obs``), which the reference code does not do; set it to false for the literal
setting. Readout: argmax of the logits (deterministic evaluation).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor

from ckil.algorithms.base import Learner, MLPConfig, TrainConfig
from ckil.algorithms.engine import Batch, MLPRuns, RunData, Runs, StackedMLP, adam
from ckil.data.transitions import Transitions
from ckil.policies import MLPPolicy

__all__ = ["BC", "BCConfig", "bc_loss"]


@dataclass(frozen=True)
class BCConfig(TrainConfig, MLPConfig):
    pass


def bc_loss(logits: Tensor, actions: Tensor) -> Tensor:
    """Per-run mean cross-entropy: ``logits`` ``(R, B, A)``, ``actions`` ``(R, B)`` -> ``(R,)``."""
    r, b, k = logits.shape
    return (
        F.cross_entropy(logits.reshape(r * b, k), actions.reshape(r * b), reduction="none")
        .view(r, b)
        .mean(dim=1)
    )


@dataclass
class BCState:
    net: StackedMLP
    opt: torch.optim.Optimizer
    data: RunData
    mlp: MLPRuns


class BC(Learner[BCConfig, BCState]):
    name = "bc"
    Config = BCConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"normalize_obs": False}}
    batchable = True

    def init_state(self, data: Sequence[Transitions], cfg: BCConfig, runs: Runs) -> BCState:
        mlp = MLPRuns.build(data, cfg, runs)
        return BCState(
            mlp.net,
            adam(mlp.net.parameters(), lr=cfg.lr),
            RunData.stack(
                [
                    {"s": mlp.normalized(r, d.states), "a": torch.as_tensor(d.actions)}
                    for r, d in enumerate(data)
                ]
            ),
            mlp,
        )

    def update(self, state: BCState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        assert batch is not None
        loss = bc_loss(state.net(batch["s"]), batch["a"])
        state.opt.zero_grad()
        loss.sum().backward()
        state.opt.step()
        return {"loss": loss}

    def policies(self, state: BCState, cfg: BCConfig) -> list[MLPPolicy]:
        return state.mlp.policies()
