"""IQ-Learn, offline, with the chi-squared divergence (Garg et al. 2021).

One network Q(s) gives a Q-value per action. With temperature alpha the soft value is

    V(s) = alpha * logsumexp(Q(s) / alpha)

and the reward implied by inverting the soft Bellman equation on an expert transition
(s, a, s', d) is

    r_hat = Q(s, a) - gamma * (1 - d) * V(s').

The offline ("value_expert") chi-squared loss on expert minibatches is

    L = -mean r_hat                                  (soft-Q term)
        + mean[V(s) - gamma * (1 - d) * V(s')]       (value term, expert states only)
        + 1 / (4 * chi2_alpha) * mean r_hat^2         (chi-squared regulariser)

The first two terms sum to mean[V(s) - Q(s, a)] = alpha * CE(softmax(Q / alpha), a): offline
IQ-Learn is temperature-scaled BC plus an L2 penalty on the implied rewards, which is what
couples Q to the dynamics. chi2_alpha (0.5 in the reference) is the divergence's
coefficient, not the temperature. There is no target network: V(s') is computed by the
network being trained and gradients flow through it, as in the reference with
``use_target=False``. The policy returned is the **final** one (the reference keeps the best
checkpoint by evaluation return, which is model selection on the environment).

Readout: an :class:`~ckil.policies.MLPPolicy` whose ``net`` outputs Q and whose
``temperature`` is alpha, so ``predict`` is argmax Q and ``action_probabilities`` is
softmax(Q / alpha).

Defaults and deviations from the reference code
-----------------------------------------------
* Network 2 x 64 ELU, Adam lr 1e-4, batch 32, gamma 0.99, chi2_alpha 0.5: as the reference.
* Temperature ``alpha``: the reference uses 0.001 for CartPole and LunarLander and 0.01 for
  Acrobot. A learner does not see the environment, so ``alpha`` is an option with default
  0.001; use ``--alpha 0.01`` or the ``acrobot`` preset for Acrobot. (The paper's Appendix
  G.7 mentions an "entropy coefficient of 0.01"; the per-environment reference values are
  used here.)
* Terminal masking: (1 - d) with d = Gymnasium ``terminated`` only
  (``Transitions.terminated``). The reference's old-Gym ``done`` also marked time-limit ends
  as terminal; here a truncated end bootstraps through its true last observation.
* Subsampling: the reference keeps every 20th (CartPole) or 5th (Acrobot, LunarLander)
  transition, each with its true s'. A learner trains on whatever transitions it is given;
  subsample with :func:`ckil.data.to_transitions` (``ckil train --stride 20``) to match.
* State normalisation: observations are standardised with the data's mean and std
  (``normalize_obs``); the reference does not normalise. The ``paper_*`` presets turn it off.
* Number of updates: the reference runs 1e5 (CartPole), 2e5 (Acrobot) and 1e6
  (LunarLander) updates. The default here is 20,000. Measured on 3 heuristic-expert
  trajectories (training seed 0, 30 evaluation episodes per checkpoint): CartPole returned
  330 / 466 / 500 / 500 / 500 / 500 after 1k / 2k / 5k / 10k / 20k / 50k updates, so it has
  converged by 5k; Acrobot (alpha 0.01) returned -85 / -116 / -89 / -135 / -86 after
  1k / 2k / 5k / 10k / 20k updates, i.e. it fluctuates from 1k on without a trend that more
  updates would fix. 20,000 leaves a margin of 4x over CartPole's convergence at a fifth of
  the reference's cost; the ``paper_*`` presets restore the reference counts.
* Critic divergence: besides the non-finite check of every logged term, max |Q| over the
  minibatch is checked every update against ``max_abs_q``; exceeding it raises
  :class:`~ckil.errors.DivergenceError` naming the critic (no clamping, which would hide it).
  In the runs above max |Q| stayed below 1.3 (it grows slowly, as nothing but the
  chi-squared term pins its level), so the default limit 1e4 only catches real divergence.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ckil.algorithms.base import (
    Learner,
    TrainingLog,
    batch_indices,
    check_bounded,
    mlp_policy_for,
    option,
    train_loop,
)
from ckil.data.transitions import Transitions


@dataclass(frozen=True)
class IQLearnConfig:
    hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the Q-network")
    activation: str = option("elu", "hidden activation", choices=("elu", "relu", "tanh"))
    lr: float = option(1e-4, "Adam learning rate", low=0, low_open=True)
    batch_size: int = option(32, "minibatch size (capped at the number of transitions)", low=1)
    steps: int = option(20_000, "number of gradient updates", low=1)
    gamma: float = option(0.99, "discount factor", low=0, high=1)
    alpha: float = option(
        1e-3,
        "soft-value temperature (reference: 0.001 CartPole/LunarLander, 0.01 Acrobot)",
        low=0,
        low_open=True,
    )
    chi2_alpha: float = option(
        0.5,
        "chi-squared coefficient: the penalty is mean r^2 / (4 chi2_alpha)",
        low=0,
        low_open=True,
    )
    normalize_obs: bool = option(True, "standardise observations with the data's mean and std")
    max_abs_q: float = option(
        1e4, "stop with a divergence error when |Q| exceeds this", low=0, low_open=True
    )
    log_every: int = option(100, "log the loss terms every this many updates", low=1)
    seed: int = option(0, "seed for initialisation and minibatch sampling", low=0)


def soft_value(q: Any, alpha: float) -> Any:
    """V(s) = alpha * logsumexp(Q(s) / alpha) over the action axis."""
    import torch

    return alpha * torch.logsumexp(q / alpha, dim=1)


def iq_learn_loss(
    q: Any,
    q_next: Any,
    actions: Any,
    terminated: Any,
    *,
    alpha: float,
    gamma: float,
    chi2_alpha: float = 0.5,
) -> dict[str, Any]:
    """The offline chi-squared IQ-Learn loss and its terms (torch scalars).

    Args:
        q: ``(B, A)`` Q(s). q_next: ``(B, A)`` Q(s'). actions: ``(B,)`` long.
        terminated: ``(B,)`` float, 1 where s' is a true terminal state.
    """
    v = soft_value(q, alpha)
    y = gamma * (1.0 - terminated) * soft_value(q_next, alpha)
    r_hat = q.gather(1, actions[:, None]).squeeze(1) - y
    softq_loss = -r_hat.mean()
    value_loss = (v - y).mean()
    chi2_loss = (r_hat**2).mean() / (4.0 * chi2_alpha)
    return {
        "loss": softq_loss + value_loss + chi2_loss,
        "softq_loss": softq_loss,
        "value_loss": value_loss,
        "chi2_loss": chi2_loss,
        "reward": r_hat.mean(),
    }


class IQLearn(Learner):
    name = "iq_learn"
    Config = IQLearnConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "acrobot": {"alpha": 0.01},
        "paper_cartpole": {"alpha": 0.001, "steps": 100_000, "normalize_obs": False},
        "paper_acrobot": {"alpha": 0.01, "steps": 200_000, "normalize_obs": False},
        "paper_lunarlander": {"alpha": 0.001, "steps": 1_000_000, "normalize_obs": False},
    }

    def _fit(
        self, data: Transitions, rng: np.random.Generator, progress: bool
    ) -> tuple[Any, TrainingLog]:
        import torch

        c: IQLearnConfig = self.config
        policy = mlp_policy_for(data, c, temperature=c.alpha)
        opt = torch.optim.Adam(policy.net.parameters(), lr=c.lr)
        s = torch.as_tensor(data.states, dtype=torch.float32)
        s2 = torch.as_tensor(data.next_states, dtype=torch.float32)
        a = torch.as_tensor(data.actions, dtype=torch.long)
        d = torch.as_tensor(data.terminated, dtype=torch.float32)

        def step(t: int) -> dict[str, float]:
            idx = torch.as_tensor(batch_indices(rng, len(data), c.batch_size))
            q = policy.net(policy.normalize(s[idx]))
            q_next = policy.net(policy.normalize(s2[idx]))
            terms = iq_learn_loss(
                q, q_next, a[idx], d[idx], alpha=c.alpha, gamma=c.gamma, chi2_alpha=c.chi2_alpha
            )
            opt.zero_grad()
            terms["loss"].backward()
            opt.step()
            q_max = float(torch.maximum(q.detach().abs().max(), q_next.detach().abs().max()))
            check_bounded(self.name, t, "critic max|Q|", q_max, c.max_abs_q)
            return {k: float(v.item()) for k, v in terms.items()} | {"q_max": q_max}

        log = train_loop(self.name, c.steps, step, log_every=c.log_every, progress=progress)
        return policy, log
