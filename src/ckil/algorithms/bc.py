"""Behavioural cloning (BC), configured as the paper's Appendix G does.

Loss: cross-entropy of softmax(f(s)) against the expert action a, over minibatches of
expert (s, a) pairs drawn uniformly with replacement.

Defaults (Appendix G): MLP 2 x 64 ELU, Adam lr 1e-3, batch 64, 10,000 updates.
Deviation: observations are standardised with the training data's mean and std
(``normalize_obs``), which the reference code does not do; set it to false for the literal
setting. Readout: argmax of the logits (deterministic evaluation).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ckil.algorithms.base import (
    Learner,
    TrainingLog,
    batch_indices,
    mlp_policy_for,
    option,
    train_loop,
)
from ckil.data.transitions import Transitions


@dataclass(frozen=True)
class BCConfig:
    hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the policy MLP")
    activation: str = option("elu", "hidden activation", choices=("elu", "relu", "tanh"))
    lr: float = option(1e-3, "Adam learning rate", low=0, low_open=True)
    batch_size: int = option(64, "minibatch size (capped at the number of transitions)", low=1)
    steps: int = option(10_000, "number of gradient updates", low=1)
    normalize_obs: bool = option(True, "standardise observations with the data's mean and std")
    log_every: int = option(100, "log the loss every this many updates", low=1)
    seed: int = option(0, "seed for initialisation and minibatch sampling", low=0)


class BC(Learner):
    name = "bc"
    Config = BCConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"normalize_obs": False}}

    def _fit(
        self, data: Transitions, rng: np.random.Generator, progress: bool
    ) -> tuple[Any, TrainingLog]:
        import torch
        import torch.nn.functional as F

        c: BCConfig = self.config
        policy = mlp_policy_for(data, c)
        opt = torch.optim.Adam(policy.net.parameters(), lr=c.lr)
        s = torch.as_tensor(data.states, dtype=torch.float32)
        a = torch.as_tensor(data.actions, dtype=torch.long)

        def step(t: int) -> dict[str, float]:
            idx = torch.as_tensor(batch_indices(rng, len(data), c.batch_size))
            loss = F.cross_entropy(policy.logits_t(s[idx]), a[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            return {"loss": loss.item()}

        log = train_loop(self.name, c.steps, step, log_every=c.log_every, progress=progress)
        return policy, log
