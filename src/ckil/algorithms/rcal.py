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
  (the logged term ``logits_max``) is checked at every log point against ``max_abs_logit``;
  exceeding it raises :class:`~ckil.errors.DivergenceError` naming the logits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from ckil.algorithms.base import Learner, MLPConfig, TrainConfig, option
from ckil.algorithms.engine import Batch, MLPRuns, RunData, Runs, StackedMLP, adam, transition_rows
from ckil.data.transitions import Transitions
from ckil.policies import MLPPolicy

__all__ = ["RCAL", "RCALConfig", "next_state_value", "rcal_loss"]


@dataclass(frozen=True)
class RCALConfig(TrainConfig, MLPConfig):
    gamma: float = option(0.99, "discount factor", low=0, high=1)
    reward_reg: float = option(1e-2, "lambda: weight of mean |implied reward|", low=0)
    next_value: str = option(
        "logsumexp",
        "V(s'): soft maximum logsumexp f(s') or softmax-weighted mean of f(s')",
        choices=("logsumexp", "softmax_mean"),
    )
    max_abs_logit: float = option(
        1e4, "stop with a divergence error when |f(s)| exceeds this", low=0, low_open=True
    )


def next_state_value(logits_next: Tensor, kind: str = "logsumexp") -> Tensor:
    """V(s') from f(s') over the last axis: ``logsumexp`` or ``softmax_mean``
    (sum_a' pi(a'|s') f(s')[a'])."""
    if kind == "logsumexp":
        return torch.logsumexp(logits_next, dim=-1)
    if kind == "softmax_mean":
        return (torch.softmax(logits_next, dim=-1) * logits_next).sum(dim=-1)
    raise ValueError(f"unknown next_value {kind!r}")


def rcal_loss(
    logits: Tensor,
    logits_next: Tensor,
    actions: Tensor,
    terminated: Tensor,
    *,
    gamma: float,
    reward_reg: float,
    next_value: str = "logsumexp",
) -> dict[str, Tensor]:
    """CE + reward_reg * mean |R_hat| and its terms, one value per run.

    Args:
        logits: ``(R, B, A)`` f(s). logits_next: ``(R, B, A)`` f(s'). actions: ``(R, B)``
            long. terminated: ``(R, B)`` float, 1 where s' is a true terminal state.
    Returns ``(R,)`` tensors (a leading run axis may be left out of every argument).
    """
    logp = torch.log_softmax(logits, dim=-1)
    f_a = logits.gather(-1, actions[..., None]).squeeze(-1)
    ce = -logp.gather(-1, actions[..., None]).squeeze(-1).mean(dim=-1)
    v_next = next_state_value(logits_next, next_value)
    r_hat = f_a - gamma * (1.0 - terminated) * v_next
    sparsity = r_hat.abs().mean(dim=-1)
    return {
        "loss": ce + reward_reg * sparsity,
        "ce": ce,
        "reward_abs": sparsity,
        "reward": r_hat.mean(dim=-1),
    }


@dataclass
class RCALState:
    net: StackedMLP
    opt: torch.optim.Optimizer
    data: RunData
    mlp: MLPRuns
    cfg: RCALConfig


class RCAL(Learner[RCALConfig, RCALState]):
    name = "rcal"
    Config = RCALConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"normalize_obs": False}}
    batchable = True
    labels: ClassVar[dict[str, str]] = {"logits_max": "logits max|f|"}

    def init_state(self, data: Sequence[Transitions], cfg: RCALConfig, runs: Runs) -> RCALState:
        mlp = MLPRuns.build(data, cfg, runs)
        opt = adam(mlp.net.parameters(), lr=cfg.lr)
        return RCALState(mlp.net, opt, transition_rows(data, mlp), mlp, cfg)

    def limits(self, cfg: RCALConfig) -> dict[str, float]:
        return {"logits_max": cfg.max_abs_logit}

    def update(self, state: RCALState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        assert batch is not None
        c = state.cfg
        f, f_next = state.net(batch["s"]), state.net(batch["s2"])
        terms = rcal_loss(
            f,
            f_next,
            batch["a"],
            batch["d"],
            gamma=c.gamma,
            reward_reg=c.reward_reg,
            next_value=c.next_value,
        )
        state.opt.zero_grad()
        terms["loss"].sum().backward()
        state.opt.step()
        big = torch.maximum(
            f.detach().abs().amax(dim=(1, 2)), f_next.detach().abs().amax(dim=(1, 2))
        )
        return {**terms, "logits_max": big}

    def policies(self, state: RCALState, cfg: RCALConfig) -> list[MLPPolicy]:
        return state.mlp.policies()
