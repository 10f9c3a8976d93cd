"""Reward-regularised classification, RCAL (Piot, Geist & Pietquin 2014), discrete form.

One network f(s) is read both as the policy's logits and as a Q-function. Inverting the
Bellman equation on an expert transition (s, a, s', d) gives the implied reward

    R_hat(s, a) = f(s)[a] - gamma * (1 - d) * V(s'),

and RCAL asks that these rewards be sparse:

    L = CE(softmax(f(s)), a) + lambda * mean |R_hat|.

Choice of V(s')
---------------
The paper's Appendix G writes V(s') as "softmax_{a'} f(s')[a']". Read as the soft maximum it
is ``logsumexp f(s')`` (the default, ``next_value="logsumexp"``), which matches the
logits-as-soft-Q reading that the CE term already implies (softmax policy = Boltzmann policy
of Q = f at temperature 1). ``next_value="softmax_mean"`` gives the other reading,
sum_a' softmax(f(s'))[a'] f(s')[a'] (the expected Q under the current policy). Gradients flow
through V(s') (no stop-gradient, no target network): the original is a single convex-style
objective in f.

Defaults and deviations
-----------------------
* There is no public reference code. lambda 1e-2 and gamma 0.99 as the EDM line of work;
  MLP 2 x 64 ELU, Adam lr 1e-3, batch 64, 10,000 updates as the paper's Appendix G.
* Terminal masking: (1 - d) with d = Gymnasium ``terminated`` only
  (``Transitions.terminated``); a truncated end bootstraps through its true last
  observation. Transitions always carry their true s'.
* Subsampling: a learner trains on whatever transitions it is given (``ckil train --stride``).
* State normalisation: standardised inputs by default (``normalize_obs``), as ckil's BC.
* Readout: argmax of the logits.
* Divergence: besides the non-finite check of every logged term, max |f| over the minibatch
  is checked every update against ``max_abs_logit``; exceeding it raises
  :class:`~ckil.errors.DivergenceError` naming the logits.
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
class RCALConfig:
    hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the policy MLP")
    activation: str = option("elu", "hidden activation", choices=("elu", "relu", "tanh"))
    lr: float = option(1e-3, "Adam learning rate", low=0, low_open=True)
    batch_size: int = option(64, "minibatch size (capped at the number of transitions)", low=1)
    steps: int = option(10_000, "number of gradient updates", low=1)
    gamma: float = option(0.99, "discount factor", low=0, high=1)
    reward_reg: float = option(1e-2, "lambda: weight of mean |implied reward|", low=0)
    next_value: str = option(
        "logsumexp",
        "V(s'): soft maximum logsumexp f(s') or softmax-weighted mean of f(s')",
        choices=("logsumexp", "softmax_mean"),
    )
    normalize_obs: bool = option(True, "standardise observations with the data's mean and std")
    max_abs_logit: float = option(
        1e4, "stop with a divergence error when |f(s)| exceeds this", low=0, low_open=True
    )
    log_every: int = option(100, "log the loss terms every this many updates", low=1)
    seed: int = option(0, "seed for initialisation and minibatch sampling", low=0)


def next_state_value(logits_next: Any, kind: str = "logsumexp") -> Any:
    """V(s') from f(s'): ``logsumexp`` or ``softmax_mean`` (sum_a' pi(a'|s') f(s')[a'])."""
    import torch

    if kind == "logsumexp":
        return torch.logsumexp(logits_next, dim=1)
    if kind == "softmax_mean":
        return (torch.softmax(logits_next, dim=1) * logits_next).sum(dim=1)
    raise ValueError(f"unknown next_value {kind!r}")


def rcal_loss(
    logits: Any,
    logits_next: Any,
    actions: Any,
    terminated: Any,
    *,
    gamma: float,
    reward_reg: float,
    next_value: str = "logsumexp",
) -> dict[str, Any]:
    """CE + reward_reg * mean |R_hat| and its terms (torch scalars).

    Args:
        logits: ``(B, A)`` f(s). logits_next: ``(B, A)`` f(s'). actions: ``(B,)`` long.
        terminated: ``(B,)`` float, 1 where s' is a true terminal state.
    """
    import torch.nn.functional as F

    ce = F.cross_entropy(logits, actions)
    v_next = next_state_value(logits_next, next_value)
    r_hat = logits.gather(1, actions[:, None]).squeeze(1) - gamma * (1.0 - terminated) * v_next
    sparsity = r_hat.abs().mean()
    return {
        "loss": ce + reward_reg * sparsity,
        "ce": ce,
        "reward_abs": sparsity,
        "reward": r_hat.mean(),
    }


class RCAL(Learner):
    name = "rcal"
    Config = RCALConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"normalize_obs": False}}

    def _fit(
        self, data: Transitions, rng: np.random.Generator, progress: bool
    ) -> tuple[Any, TrainingLog]:
        import torch

        c: RCALConfig = self.config
        policy = mlp_policy_for(data, c)
        opt = torch.optim.Adam(policy.net.parameters(), lr=c.lr)
        s = torch.as_tensor(data.states, dtype=torch.float32)
        s2 = torch.as_tensor(data.next_states, dtype=torch.float32)
        a = torch.as_tensor(data.actions, dtype=torch.long)
        d = torch.as_tensor(data.terminated, dtype=torch.float32)

        def step(t: int) -> dict[str, float]:
            idx = torch.as_tensor(batch_indices(rng, len(data), c.batch_size))
            f, f_next = policy.logits_t(s[idx]), policy.logits_t(s2[idx])
            terms = rcal_loss(
                f,
                f_next,
                a[idx],
                d[idx],
                gamma=c.gamma,
                reward_reg=c.reward_reg,
                next_value=c.next_value,
            )
            opt.zero_grad()
            terms["loss"].backward()
            opt.step()
            f_max = float(torch.maximum(f.detach().abs().max(), f_next.detach().abs().max()))
            check_bounded(self.name, t, "logits max|f|", f_max, c.max_abs_logit)
            return {k: float(v.item()) for k, v in terms.items()}

        log = train_loop(self.name, c.steps, step, log_every=c.log_every, progress=progress)
        return policy, log
