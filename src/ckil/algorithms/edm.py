"""Energy-based Distribution Matching, EDM (Jarrett, Bica & van der Schaar 2020).

One network f(s) gives the policy's logits and, through the joint energy model of JEM
(Grathwohl et al. 2020), an unnormalised state density

    log rho(s) = logsumexp f(s) + const,  i.e. energy E(s) = -logsumexp f(s).

The loss on a minibatch of expert pairs (s_p, a) and a batch of samples s_q from the model's
own density is

    L = L_pi + L_rho + L_rho^2
    L_pi  = CE(softmax(f(s_p)), a)
    L_rho = mean logsumexp f(s_q) - mean logsumexp f(s_p)

L_rho is the (negated) maximum-likelihood surrogate of the occupancy model, and L_rho^2 is
the stabiliser the reference adds. L_rho is logged on its own because L_rho^2 can hide a
diverging energy.

Samples s_q come from persistent SGLD: a replay buffer of ``buffer_size`` states; each
update draws ``batch_size`` entries, re-initialises each with probability ``reinit_prob``,
runs ``sgld_steps`` steps of

    x <- x + sgld_step * grad_x logsumexp f(x) + sgld_noise * N(0, I),

and writes the detached result back to the buffer.

SGLD initialisation and the state scale
---------------------------------------
The reference starts the buffer (and every re-initialisation) at Uniform(-1, 1)^d in raw
state coordinates, which ignores the state scale (CartPole velocities, Acrobot angular
velocities and LunarLander coordinates have very different ranges). Here SGLD runs in the
network's input coordinates: with ``normalize_obs`` (the default) those are the states
standardised by the expert data's mean and std, so Uniform(-``sgld_init_scale``,
``sgld_init_scale``)^d with the default scale 1 is a box of +-1 standard deviation around
the expert mean in every dimension. With ``normalize_obs=False`` (the ``paper`` preset) it
is the reference's literal raw-coordinate box.

Defaults and deviations from the reference code
-----------------------------------------------
* MLP 2 x 64 ELU, Adam lr 1e-3, 10,000 updates, as the paper's Appendix G (and BC).
* Batch 64, as Appendix G states for all comparators; the EDM code uses 32.
* SGLD: buffer 10,000, 20 steps, step 0.01, noise 0.01, re-initialisation 0.05 (JEM's
  settings with EDM's step size), as the reference.
* gamma and terminal masking: not used (EDM models the state occupancy, not a Bellman
  equation); ``Transitions.terminated`` is ignored.
* Subsampling: the reference keeps every 20th (s, a) pair of each trajectory; a learner
  trains on whatever transitions it is given (``ckil train --stride 20`` to match).
* State normalisation: standardised inputs by default (see above); the reference does not
  normalise. Readout: argmax of the logits.
* Divergence: besides the non-finite check of every logged term, max |logsumexp f| over the
  expert and SGLD batches (the logged term ``energy_max``) is checked at every log point
  against ``max_abs_energy``, and the SGLD samples (``sgld_x_max``) against 1e6; exceeding
  either raises :class:`~ckil.errors.DivergenceError` naming the term (nothing is clamped,
  which would hide it).
* Batched runs: each run has its own replay buffer, minibatches, re-initialisations
  (numpy generator) and SGLD noise (torch generator).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from ckil.algorithms.base import Learner, MLPConfig, TrainConfig, option
from ckil.algorithms.engine import Batch, MLPRuns, RunData, Runs, StackedMLP, adam
from ckil.data.transitions import Transitions
from ckil.policies import MLPPolicy

__all__ = ["EDM", "EDMConfig", "edm_loss", "sgld"]

# SGLD samples further than this from the origin (network-input coordinates) mean the chains
# have run away; training stops with a DivergenceError naming them.
_MAX_X = 1e6


@dataclass(frozen=True)
class EDMConfig(TrainConfig, MLPConfig):
    hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the policy/energy MLP")
    batch_size: int = option(
        64, "expert minibatch size (capped at the data size) and SGLD batch size", low=1
    )
    buffer_size: int = option(10_000, "SGLD replay buffer size (states)", low=1)
    sgld_steps: int = option(20, "SGLD steps per update", low=1)
    sgld_step: float = option(0.01, "SGLD step size on grad logsumexp f", low=0, low_open=True)
    sgld_noise: float = option(0.01, "SGLD Gaussian noise std", low=0)
    reinit_prob: float = option(
        0.05, "probability of re-initialising a drawn buffer entry", low=0, high=1
    )
    sgld_init_scale: float = option(
        1.0,
        "SGLD initialisation Uniform(-scale, scale) in network-input (standardised) coordinates",
        low=0,
        low_open=True,
    )
    max_abs_energy: float = option(
        1e4, "stop with a divergence error when |logsumexp f| exceeds this", low=0, low_open=True
    )
    seed: int = option(0, "seed for initialisation, minibatches and SGLD", low=0)


def edm_loss(logits_p: Tensor, actions: Tensor, logits_q: Tensor) -> dict[str, Tensor]:
    """L_pi + L_rho + L_rho^2 and its terms, one value per run.

    Args:
        logits_p: ``(R, B, A)`` f(s_p) on expert states. actions: ``(R, B)`` long expert
            actions. logits_q: ``(R, M, A)`` f(s_q) on SGLD samples.
    Returns ``(R,)`` tensors (a leading run axis may be left out of every argument).
    """
    loss_pi = -torch.log_softmax(logits_p, dim=-1).gather(-1, actions[..., None]).squeeze(-1)
    loss_pi = loss_pi.mean(dim=-1)
    lse_p = torch.logsumexp(logits_p, dim=-1)
    lse_q = torch.logsumexp(logits_q, dim=-1)
    loss_rho = lse_q.mean(dim=-1) - lse_p.mean(dim=-1)
    return {
        "loss": loss_pi + loss_rho + loss_rho**2,
        "loss_pi": loss_pi,
        "loss_rho": loss_rho,
        "energy_data": -lse_p.mean(dim=-1),
        "energy_sgld": -lse_q.mean(dim=-1),
    }


def sgld(
    net: Callable[[Tensor], Tensor],
    x: Tensor,
    n_steps: int,
    step: float,
    noise: float,
    draw_noise: Callable[[Sequence[int]], Tensor] | None = None,
) -> Tensor:
    """``n_steps`` of x <- x + step * grad_x logsumexp net(x) + noise * N(0, I); detached.

    ``x`` is ``(R, M, d)``; ``draw_noise(shape)`` gives the ``(R, M, d)`` normals (default
    torch's global generator)."""
    x = x.detach().clone()
    for _ in range(n_steps):
        x.requires_grad_(True)
        (g,) = torch.autograd.grad(torch.logsumexp(net(x), dim=-1).sum(), x)
        eps = torch.randn_like(x) if draw_noise is None else draw_noise(x.shape[1:])
        x = (x + step * g + noise * eps).detach()
    return x


@dataclass
class EDMState:
    net: StackedMLP
    opt: torch.optim.Optimizer
    data: RunData
    mlp: MLPRuns
    buffer: Tensor
    runs: Runs
    cfg: EDMConfig


class EDM(Learner[EDMConfig, EDMState]):
    name = "edm"
    Config = EDMConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"normalize_obs": False}}
    batchable = True
    labels: ClassVar[dict[str, str]] = {
        "energy_max": "energy max|logsumexp f|",
        "sgld_x_max": "SGLD samples max|x|",
    }

    def init_state(self, data: Sequence[Transitions], cfg: EDMConfig, runs: Runs) -> EDMState:
        mlp = MLPRuns.build(data, cfg, runs)
        opt = adam(mlp.net.parameters(), lr=cfg.lr)
        # Network-input coordinates throughout: SGLD samples and the buffer live there.
        rows = RunData.stack(
            [
                {"x": mlp.normalized(r, d.states), "a": torch.as_tensor(d.actions)}
                for r, d in enumerate(data)
            ]
        )
        buffer = torch.stack(
            [self._uniform(rng, cfg.buffer_size, mlp.obs_dim, cfg) for rng in runs.rngs]
        )
        return EDMState(mlp.net, opt, rows, mlp, buffer, runs, cfg)

    @staticmethod
    def _uniform(rng: np.random.Generator, n: int, d: int, cfg: EDMConfig) -> Tensor:
        s = cfg.sgld_init_scale
        return torch.as_tensor(rng.uniform(-s, s, (n, d)), dtype=torch.float32)

    def limits(self, cfg: EDMConfig) -> dict[str, float]:
        return {"energy_max": cfg.max_abs_energy, "sgld_x_max": _MAX_X}

    def update(self, state: EDMState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        assert batch is not None
        c, runs, d = state.cfg, state.runs, state.mlp.obs_dim
        slots, starts = [], []
        for r, rng in enumerate(runs.rngs):
            sl = torch.as_tensor(rng.integers(0, c.buffer_size, size=c.batch_size))
            start = state.buffer[r, sl]
            fresh = torch.as_tensor(rng.random(c.batch_size) < c.reinit_prob)
            start[fresh] = self._uniform(rng, int(fresh.sum()), d, c)
            slots.append(sl)
            starts.append(start)
        x_q = sgld(
            state.net, torch.stack(starts), c.sgld_steps, c.sgld_step, c.sgld_noise, runs.randn
        )
        for r, sl in enumerate(slots):
            state.buffer[r, sl] = x_q[r]
        logits_p, logits_q = state.net(batch["x"]), state.net(x_q)
        terms = edm_loss(logits_p, batch["a"], logits_q)
        state.opt.zero_grad()
        terms["loss"].sum().backward()
        state.opt.step()
        with torch.no_grad():
            lse = torch.logsumexp(torch.cat([logits_p, logits_q], dim=1), dim=-1)
        return {
            **terms,
            "energy_max": lse.abs().amax(dim=1),
            "sgld_x_max": x_q.abs().amax(dim=(1, 2)),
        }

    def policies(self, state: EDMState, cfg: EDMConfig) -> list[MLPPolicy]:
        return state.mlp.policies()
