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
* Temperature ``alpha``: the reference sets it per environment (0.001 CartPole and
  LunarLander, 0.01 Acrobot). A learner does not see the environment, so ``alpha`` is an
  option with default 0.001; the benchmark profiles set the per-environment values
  (``env_overrides`` in ``bench/profiles/*.toml``). The paper's Appendix G.7 mentions an
  "entropy coefficient of 0.01".
* Terminal masking: (1 - d) with d = Gymnasium ``terminated`` only
  (``Transitions.terminated``). The reference's old-Gym ``done`` also marked time-limit ends
  as terminal; here a truncated end bootstraps through its true last observation.
* Subsampling: the reference keeps every 20th (CartPole) or 5th (Acrobot, LunarLander)
  transition, each with its true s'. A learner trains on whatever transitions it is given;
  subsample with :func:`ckil.data.to_transitions` (``ckil train --stride 20``) to match.
* State normalisation: observations are standardised with the data's mean and std
  (``normalize_obs``); the reference does not normalise (the ``paper`` preset turns it off).
* Number of updates: the reference runs 1e5 (CartPole), 2e5 (Acrobot) and 1e6
  (LunarLander) updates; the default here is 20,000, where the final return has
  plateaued on all three environments at τ = 1 and 3 (docs/results/convergence.md: no
  change from 20k to 40k). The paper profile's ``iq_learn_reference_code`` table holds
  the reference counts.
* Critic divergence: besides the non-finite check of every logged term, max |Q| over the
  minibatch (the logged term ``q_max``) is checked at every log point against
  ``max_abs_q``; exceeding it raises :class:`~ckil.errors.DivergenceError` naming the critic
  (no clamping, which would hide it).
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

__all__ = ["IQLearn", "IQLearnConfig", "iq_learn_loss", "soft_value"]


@dataclass(frozen=True)
class IQLearnConfig(TrainConfig, MLPConfig):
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
    max_abs_q: float = option(
        1e4, "stop with a divergence error when |Q| exceeds this", low=0, low_open=True
    )


def soft_value(q: Tensor, alpha: float) -> Tensor:
    """V(s) = alpha * logsumexp(Q(s) / alpha) over the action (last) axis."""
    return alpha * torch.logsumexp(q / alpha, dim=-1)


def iq_learn_loss(
    q: Tensor,
    q_next: Tensor,
    actions: Tensor,
    terminated: Tensor,
    *,
    alpha: float,
    gamma: float,
    chi2_alpha: float = 0.5,
) -> dict[str, Tensor]:
    """The offline chi-squared IQ-Learn loss and its terms, one value per run.

    Args:
        q: ``(R, B, A)`` Q(s). q_next: ``(R, B, A)`` Q(s'). actions: ``(R, B)`` long.
        terminated: ``(R, B)`` float, 1 where s' is a true terminal state.
    Returns ``(R,)`` tensors (a leading run axis may be left out of every argument).
    """
    v = soft_value(q, alpha)
    y = gamma * (1.0 - terminated) * soft_value(q_next, alpha)
    r_hat = q.gather(-1, actions[..., None]).squeeze(-1) - y
    softq_loss = -r_hat.mean(dim=-1)
    value_loss = (v - y).mean(dim=-1)
    chi2_loss = (r_hat**2).mean(dim=-1) / (4.0 * chi2_alpha)
    return {
        "loss": softq_loss + value_loss + chi2_loss,
        "softq_loss": softq_loss,
        "value_loss": value_loss,
        "chi2_loss": chi2_loss,
        "reward": r_hat.mean(dim=-1),
    }


@dataclass
class IQLearnState:
    net: StackedMLP
    opt: torch.optim.Optimizer
    data: RunData
    mlp: MLPRuns
    cfg: IQLearnConfig


class IQLearn(Learner[IQLearnConfig, IQLearnState]):
    name = "iq_learn"
    Config = IQLearnConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"normalize_obs": False}}
    batchable = True
    labels: ClassVar[dict[str, str]] = {"q_max": "critic max|Q|"}

    def init_state(
        self, data: Sequence[Transitions], cfg: IQLearnConfig, runs: Runs
    ) -> IQLearnState:
        mlp = MLPRuns.build(data, cfg, runs, temperature=cfg.alpha)
        opt = adam(mlp.net.parameters(), lr=cfg.lr)
        return IQLearnState(mlp.net, opt, transition_rows(data, mlp), mlp, cfg)

    def limits(self, cfg: IQLearnConfig) -> dict[str, float]:
        return {"q_max": cfg.max_abs_q}

    def update(self, state: IQLearnState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        assert batch is not None
        c = state.cfg
        q, q_next = state.net(batch["s"]), state.net(batch["s2"])
        terms = iq_learn_loss(
            q, q_next, batch["a"], batch["d"], alpha=c.alpha, gamma=c.gamma, chi2_alpha=c.chi2_alpha
        )
        state.opt.zero_grad()
        terms["loss"].sum().backward()
        state.opt.step()
        q_max = torch.maximum(
            q.detach().abs().amax(dim=(1, 2)), q_next.detach().abs().amax(dim=(1, 2))
        )
        return {**terms, "q_max": q_max}

    def policies(self, state: IQLearnState, cfg: IQLearnConfig) -> list[MLPPolicy]:
        return state.mlp.policies()
