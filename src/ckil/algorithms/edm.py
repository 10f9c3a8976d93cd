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
  expert and SGLD batches is checked every update against ``max_abs_energy``, and the SGLD
  samples against 1e6; exceeding either raises :class:`~ckil.errors.DivergenceError` naming
  the term (nothing is clamped, which would hide it).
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

# SGLD samples further than this from the origin (network-input coordinates) mean the chains
# have run away; training stops with a DivergenceError naming them.
_MAX_X = 1e6


@dataclass(frozen=True)
class EDMConfig:
    hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the policy/energy MLP")
    activation: str = option("elu", "hidden activation", choices=("elu", "relu", "tanh"))
    lr: float = option(1e-3, "Adam learning rate", low=0, low_open=True)
    batch_size: int = option(
        64, "expert minibatch size (capped at the data size) and SGLD batch size", low=1
    )
    steps: int = option(10_000, "number of gradient updates", low=1)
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
    normalize_obs: bool = option(True, "standardise observations with the data's mean and std")
    max_abs_energy: float = option(
        1e4, "stop with a divergence error when |logsumexp f| exceeds this", low=0, low_open=True
    )
    log_every: int = option(100, "log the loss terms every this many updates", low=1)
    seed: int = option(0, "seed for initialisation, minibatches and SGLD", low=0)


def edm_loss(logits_p: Any, actions: Any, logits_q: Any) -> dict[str, Any]:
    """L_pi + L_rho + L_rho^2 and its terms (torch scalars).

    Args:
        logits_p: ``(B, A)`` f(s_p) on expert states. actions: ``(B,)`` long expert actions.
        logits_q: ``(M, A)`` f(s_q) on SGLD samples.
    """
    import torch
    import torch.nn.functional as F

    loss_pi = F.cross_entropy(logits_p, actions)
    lse_p = torch.logsumexp(logits_p, dim=1)
    lse_q = torch.logsumexp(logits_q, dim=1)
    loss_rho = lse_q.mean() - lse_p.mean()
    return {
        "loss": loss_pi + loss_rho + loss_rho**2,
        "loss_pi": loss_pi,
        "loss_rho": loss_rho,
        "energy_data": -lse_p.mean(),
        "energy_sgld": -lse_q.mean(),
    }


def sgld(net: Any, x: Any, n_steps: int, step: float, noise: float) -> Any:
    """``n_steps`` of x <- x + step * grad_x logsumexp net(x) + noise * N(0, I); detached."""
    import torch

    x = x.detach().clone()
    for _ in range(n_steps):
        x.requires_grad_(True)
        (g,) = torch.autograd.grad(torch.logsumexp(net(x), dim=1).sum(), x)
        x = (x + step * g + noise * torch.randn_like(x)).detach()
    return x


class EDM(Learner):
    name = "edm"
    Config = EDMConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {"paper": {"normalize_obs": False}}

    def _fit(
        self, data: Transitions, rng: np.random.Generator, progress: bool
    ) -> tuple[Any, TrainingLog]:
        import torch

        c: EDMConfig = self.config
        policy = mlp_policy_for(data, c)
        net = policy.net
        opt = torch.optim.Adam(net.parameters(), lr=c.lr)
        # Network-input coordinates throughout: SGLD samples and the buffer live there.
        x = policy.normalize(torch.as_tensor(data.states, dtype=torch.float32))
        a = torch.as_tensor(data.actions, dtype=torch.long)
        d, scale = data.obs_dim, c.sgld_init_scale

        def uniform(n: int) -> Any:
            return torch.as_tensor(rng.uniform(-scale, scale, (n, d)), dtype=torch.float32)

        buffer = uniform(c.buffer_size)

        def step(t: int) -> dict[str, float]:
            idx = torch.as_tensor(batch_indices(rng, len(data), c.batch_size))
            slots = torch.as_tensor(rng.integers(0, c.buffer_size, size=c.batch_size))
            start = buffer[slots]
            fresh = torch.as_tensor(rng.random(c.batch_size) < c.reinit_prob)
            start[fresh] = uniform(int(fresh.sum()))
            x_q = sgld(net, start, c.sgld_steps, c.sgld_step, c.sgld_noise)
            check_bounded(self.name, t, "SGLD samples max|x|", float(x_q.abs().max()), _MAX_X)
            buffer[slots] = x_q
            logits_p, logits_q = net(x[idx]), net(x_q)
            terms = edm_loss(logits_p, a[idx], logits_q)
            opt.zero_grad()
            terms["loss"].backward()
            opt.step()
            with torch.no_grad():
                lse = torch.logsumexp(torch.cat([logits_p, logits_q]), dim=1)
            check_bounded(
                self.name, t, "energy max|logsumexp f|", float(lse.abs().max()), c.max_abs_energy
            )
            return {k: float(v.item()) for k, v in terms.items()}

        log = train_loop(self.name, c.steps, step, log_every=c.log_every, progress=progress)
        return policy, log
