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

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ckil.algorithms.base import Learner, TrainingLog, batch_indices, obs_stats, option, train_loop
from ckil.data.transitions import Transitions
from ckil.errors import ConfigError, DataError
from ckil.policies import MLPPolicy, build_mlp

__all__ = ["AVRIL", "AVRILConfig", "avril_loss"]


@dataclass(frozen=True)
class AVRILConfig:
    hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the Q-network")
    encoder_hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the reward encoder")
    activation: str = option("elu", "hidden activation", choices=("elu", "relu", "tanh"))
    lr: float = option(1e-4, "Adam learning rate (both networks)", low=0, low_open=True)
    batch_size: int = option(64, "minibatch size (capped at the number of quadruples)", low=1)
    steps: int = option(5_000, "number of gradient updates", low=1)
    gamma: float = option(1.0, "discount in the TD error (the reference uses 1)", low=0, high=1)
    state_only: bool = option(True, "state-only reward (else one reward per action)")
    log_sigma_min: float = option(-5.0, "lower clamp of the encoder's log sigma")
    log_sigma_max: float = option(5.0, "upper clamp of the encoder's log sigma")
    normalize_obs: bool = option(True, "standardise observations with the data's mean and std")
    log_every: int = option(100, "log the loss every this many updates", low=1)
    seed: int = option(0, "seed for initialisation and minibatch sampling", low=0)

    def check(self) -> None:
        if not self.log_sigma_min < self.log_sigma_max:
            raise ConfigError(
                f"avril: log_sigma_min ({self.log_sigma_min}) must be below "
                f"log_sigma_max ({self.log_sigma_max})"
            )


def avril_loss(
    q: Any, q_next: Any, a: Any, a_next: Any, mu: Any, log_sigma: Any, gamma: float
) -> dict[str, Any]:
    """The negated ELBO and its three terms.

    ``q``, ``q_next``: (B, K) Q-values at s and s'; ``a``, ``a_next``: (B,) actions;
    ``mu``, ``log_sigma``: (B,) reward parameters at (s, a) (already clamped).
    """
    import math

    import torch

    q_a = q.gather(1, a[:, None]).squeeze(1)
    q_next_a = q_next.gather(1, a_next[:, None]).squeeze(1)
    td = q_a - gamma * q_next_a
    var = torch.exp(2.0 * log_sigma)
    td_nll = (0.5 * math.log(2 * math.pi) + log_sigma + 0.5 * (td - mu) ** 2 / var).mean()
    kl = (0.5 * (-2.0 * log_sigma - 1.0 + var + mu**2)).mean()
    nll = -torch.log_softmax(q, dim=1).gather(1, a[:, None]).mean()
    return {"loss": nll + kl + td_nll, "nll": nll, "kl": kl, "td_nll": td_nll}


class AVRIL(Learner):
    name = "avril"
    Config = AVRILConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"normalize_obs": False}}

    def _fit(
        self, data: Transitions, rng: np.random.Generator, progress: bool
    ) -> tuple[Any, TrainingLog]:
        import torch

        c: AVRILConfig = self.config
        quads = data.quadruples()
        if len(quads) == 0:
            raise DataError(
                "avril: needs (s, a, s', a') quadruples, but no transition has a known next "
                "action (every episode has a single step, or the subsampling kept only last steps)"
            )
        k = data.n_actions
        mean, std = obs_stats(quads.states) if c.normalize_obs else (None, None)
        policy = MLPPolicy(quads.obs_dim, k, c.hidden, c.activation, mean, std)
        encoder = build_mlp(
            quads.obs_dim, 2 if c.state_only else 2 * k, c.encoder_hidden, c.activation
        )
        opt = torch.optim.Adam([*policy.net.parameters(), *encoder.parameters()], lr=c.lr)
        s = torch.as_tensor(quads.states, dtype=torch.float32)
        s2 = torch.as_tensor(quads.next_states, dtype=torch.float32)
        a = torch.as_tensor(quads.actions, dtype=torch.long)
        a2 = torch.as_tensor(quads.next_actions, dtype=torch.long)

        def step(t: int) -> dict[str, float]:
            idx = torch.as_tensor(batch_indices(rng, len(quads), c.batch_size))
            r = encoder(policy.normalize(s[idx]))
            if c.state_only:
                mu, log_sigma = r[:, 0], r[:, 1]
            else:
                mu = r[:, :k].gather(1, a[idx, None]).squeeze(1)
                log_sigma = r[:, k:].gather(1, a[idx, None]).squeeze(1)
            log_sigma = log_sigma.clamp(c.log_sigma_min, c.log_sigma_max)
            terms = avril_loss(
                policy.logits_t(s[idx]),
                policy.logits_t(s2[idx]),
                a[idx],
                a2[idx],
                mu,
                log_sigma,
                c.gamma,
            )
            opt.zero_grad()
            terms["loss"].backward()
            opt.step()
            return {key: float(v.item()) for key, v in terms.items()}

        log = train_loop(self.name, c.steps, step, log_every=c.log_every, progress=progress)
        log.info["quadruples"] = len(quads)
        return policy, log
