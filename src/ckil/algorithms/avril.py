"""AVRIL: approximate variational reward imitation learning (Chan & van der Schaar 2021).

Networks
--------
* Q-network Q(s): MLP 2 x 64 ELU with one output per action. It is the policy: actions are
  softmax(Q(s)) and the readout is argmax Q.
* Reward encoder q(R | s): MLP 2 x 64 ELU giving (μ(s), log σ(s)) of a Gaussian over the
  reward. ``state_only=True`` (the reference default) gives one (μ, log σ) per state;
  ``state_only=False`` gives one per action, read at the taken action a.

Loss (the ELBO, negated; see :func:`avril_loss`)
-----------------------------------------------
On quadruples (s, a, s', a') from within one episode, with td = Q(s)[a] − γ·Q(s')[a'],

    L = −mean log softmax(Q(s))[a]                   (policy likelihood)
        + mean KL(N(μ(s), σ(s)²) ‖ N(0, 1))          (prior on the reward)
        − mean log N(td; μ(s), σ(s)²)                (the TD error is a reward sample).

All three terms have weight 1, as in the reference code. log σ is clamped to
[``log_sigma_min``, ``log_sigma_max``] = [-5, 5] before use, so neither a collapsing nor an
exploding σ can make the likelihood non-finite (a clamped value passes no gradient).

Choices and deviations
----------------------
* γ: default 1.0. The reference code omits γ from the TD error (effectively γ = 1) and the
  paper's Appendix G states γ = 1; the AVRIL paper writes γ. Set ``gamma=0.99`` for that.
* Quadruples: only transitions with a known next action (``Transitions.has_next_action``).
  The last step of each episode has no a' and is dropped from every term, including the
  likelihood term, exactly as the reference's (s_t, s_{t+1}) pairs are built; a true
  terminal is always such a last step, so no terminal masking is needed.
* Minibatches: uniform with replacement (the reference walks shuffled epochs).
* Settings: Adam lr 1e-4, batch 64, 5,000 updates (the reference's example).
* Observations are standardised with the data's mean and std (``normalize_obs``); the
  reference does not do this (the ``paper`` preset turns it off).
* Final checkpoint; no model selection.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from ckil.algorithms.base import Learner, MLPConfig, TrainConfig, option
from ckil.algorithms.engine import Batch, MLPRuns, RunData, Runs, StackedMLP, adam
from ckil.data.transitions import Transitions
from ckil.errors import ConfigError, DataError
from ckil.policies import MLPPolicy, build_mlp

__all__ = ["AVRIL", "AVRILConfig", "avril_loss"]


@dataclass(frozen=True)
class AVRILConfig(TrainConfig, MLPConfig):
    hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the Q-network")
    encoder_hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the reward encoder")
    lr: float = option(1e-4, "Adam learning rate (both networks)", low=0, low_open=True)
    batch_size: int = option(64, "minibatch size (capped at the number of quadruples)", low=1)
    steps: int = option(5_000, "number of gradient updates", low=1)
    gamma: float = option(1.0, "discount in the TD error (the reference uses 1)", low=0, high=1)
    state_only: bool = option(True, "state-only reward (else one reward per action)")
    log_sigma_min: float = option(-5.0, "lower clamp of the encoder's log sigma")
    log_sigma_max: float = option(5.0, "upper clamp of the encoder's log sigma")

    def check(self) -> None:
        if not self.log_sigma_min < self.log_sigma_max:
            raise ConfigError(
                f"avril: log_sigma_min ({self.log_sigma_min}) must be below "
                f"log_sigma_max ({self.log_sigma_max})"
            )


def avril_loss(
    q: Tensor,
    q_next: Tensor,
    a: Tensor,
    a_next: Tensor,
    mu: Tensor,
    log_sigma: Tensor,
    gamma: float,
) -> dict[str, Tensor]:
    """The negated ELBO and its three terms, one value per run.

    ``q``, ``q_next``: ``(R, B, K)`` Q-values at s and s'; ``a``, ``a_next``: ``(R, B)``
    actions; ``mu``, ``log_sigma``: ``(R, B)`` reward parameters at (s, a) (already
    clamped). Returns ``(R,)`` tensors (a leading run axis may be left out everywhere).
    """
    q_a = q.gather(-1, a[..., None]).squeeze(-1)
    q_next_a = q_next.gather(-1, a_next[..., None]).squeeze(-1)
    td = q_a - gamma * q_next_a
    var = torch.exp(2.0 * log_sigma)
    td_nll = (0.5 * math.log(2 * math.pi) + log_sigma + 0.5 * (td - mu) ** 2 / var).mean(dim=-1)
    kl = (0.5 * (-2.0 * log_sigma - 1.0 + var + mu**2)).mean(dim=-1)
    nll = -torch.log_softmax(q, dim=-1).gather(-1, a[..., None]).squeeze(-1).mean(dim=-1)
    return {"loss": nll + kl + td_nll, "nll": nll, "kl": kl, "td_nll": td_nll}


@dataclass
class AVRILState:
    q: StackedMLP
    encoder: StackedMLP
    opt: torch.optim.Optimizer
    data: RunData
    mlp: MLPRuns
    cfg: AVRILConfig
    n_actions: int


def _quadruples(data: Transitions) -> Transitions:
    quads = data.quadruples()
    if len(quads) == 0:
        raise DataError(
            "avril: needs (s, a, s', a') quadruples, but no transition has a known next "
            "action (every episode has a single step, or the subsampling kept only last steps)"
        )
    return quads


class AVRIL(Learner[AVRILConfig, AVRILState]):
    name = "avril"
    Config = AVRILConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"normalize_obs": False}}
    batchable = True

    def group_key(self, data: Transitions, cfg: AVRILConfig) -> Hashable:
        return min(cfg.batch_size, len(data.quadruples()))

    def init_state(self, data: Sequence[Transitions], cfg: AVRILConfig, runs: Runs) -> AVRILState:
        quads = [_quadruples(d) for d in data]
        k = quads[0].n_actions
        out = 2 if cfg.state_only else 2 * k
        d = quads[0].obs_dim
        nets = runs.build(
            lambda: (
                build_mlp(d, k, cfg.hidden, cfg.activation),
                build_mlp(d, out, cfg.encoder_hidden, cfg.activation),
            )
        )
        q = StackedMLP.from_modules([n[0] for n in nets], cfg.activation)
        encoder = StackedMLP.from_modules([n[1] for n in nets], cfg.activation)
        mlp = MLPRuns.from_net(q, quads, standardize=cfg.normalize_obs)
        opt = adam([*q.parameters(), *encoder.parameters()], lr=cfg.lr)
        rows = RunData.stack(
            [
                {
                    "s": mlp.normalized(r, qd.states),
                    "s2": mlp.normalized(r, qd.next_states),
                    "a": torch.as_tensor(qd.actions, dtype=torch.long),
                    "a2": torch.as_tensor(qd.next_actions, dtype=torch.long),
                }
                for r, qd in enumerate(quads)
            ]
        )
        runs.info("quadruples", [len(qd) for qd in quads])
        return AVRILState(q, encoder, opt, rows, mlp, cfg, k)

    def update(self, state: AVRILState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        assert batch is not None
        c, k = state.cfg, state.n_actions
        a = batch["a"]
        r = state.encoder(batch["s"])
        if c.state_only:
            mu, log_sigma = r[..., 0], r[..., 1]
        else:
            mu = r[..., :k].gather(-1, a[..., None]).squeeze(-1)
            log_sigma = r[..., k:].gather(-1, a[..., None]).squeeze(-1)
        log_sigma = log_sigma.clamp(c.log_sigma_min, c.log_sigma_max)
        terms = avril_loss(
            state.q(batch["s"]), state.q(batch["s2"]), a, batch["a2"], mu, log_sigma, c.gamma
        )
        state.opt.zero_grad()
        terms["loss"].sum().backward()
        state.opt.step()
        return terms

    def policies(self, state: AVRILState, cfg: AVRILConfig) -> list[MLPPolicy]:
        return state.mlp.policies()
