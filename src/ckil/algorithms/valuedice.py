"""ValueDICE, offline, for discrete actions (Kostrikov, Nachum & Tompson 2019).

Offline ValueDICE is known to behave close to BC at best: with the replay regularisation
set to 0 (the strictly batch setting) the objective only ever sees expert states, so the
actor gets no signal about states off the expert's path. Expect it to be weak.

Networks
--------
* ν(s, a): input ``[s_norm, absorbing flag, a_vec]`` (``a_vec`` is one-hot or relaxed
  one-hot), MLP 2 x 64 ReLU, orthogonal initialisation, scalar output.
* Actor: categorical logits MLP over ``s_norm``, 2 x 64 ReLU, orthogonal initialisation.
* Width: the paper's Appendix G ran both networks with 64-unit layers; the reference code
  uses 256. The default follows the paper (it is also ~4x cheaper on CPU: about 6 ms against
  25 ms per update, measured on the shared 1-core machine); the ``reference_code`` preset
  sets 2 x 256. The paper also mentions two more 64-unit layers after the action is merged
  into ν; ckil's ν takes the action at its input, as the reference code does.
* The actor's action enters ν as a straight-through Gumbel-softmax sample (``gumbel_hard``,
  default true): the forward value is an exact one-hot, like the expert's actions, and the
  gradient is that of the relaxed sample (temperature ``gumbel_temperature``, default 1.0,
  the ``torch.nn.functional.gumbel_softmax`` default). With the relaxed (soft) sample alone
  (``gumbel_hard = false``) ν could tell the actor's inputs from the expert's by how peaked
  the action vector is, and learn that instead of the states' values.

Loss (replay regularisation 0; see :func:`valuedice_objective`)
-------------------------------------------------------------
With Δ = ν(s, a_E) − γ·ν(s', ã'_π) and s0 = the expert batch states (as in the code),

    J = log mean exp(Δ) − (1 − γ)·mean ν(s0, ã0_π).

ν minimises J + ``grad_penalty`` · GP; the actor minimises −J + 1e-4 · orthogonal
regularisation of its hidden layers (Σ over layers of the squared off-diagonal entries of
W Wᵀ, the reference's form). The reference computes the log-mean-exp through a
stop-gradient softmax-weighted mean, which has the same gradient; ckil logs the true J.

Absorbing states
----------------
A transition into a true terminal (``Transitions.terminated``; never a time-limit end) gets
the absorbing state as s': the zero state with the indicator dimension set to 1. For each
such transition one absorbing -> absorbing transition is added, as the reference's
``add_absorbing_states`` does per terminal episode. At an absorbing state every action is
the same, so ν sees the zero action vector there, for the expert and the actor alike (the
reference feeds the actor's action; discrete actions make the zero vector the natural
"no choice" input, and it keeps the actor a plain policy over real observations).

Gradient penalty offline (a documented choice)
-----------------------------------------------
The reference penalises ‖∇ν‖ at random interpolations between expert and replay inputs
(coefficient 10). Offline there is no replay data. ``grad_penalty_mode="interpolate"``
(default) interpolates between the expert input (s, a_E) and the actor's input
(s, ã_π(s)) at the same state, and likewise between (s', a'_E) and (s', ã'_π) where the
next expert action is known (elsewhere the policy input is used on both sides); both sets
of points enter ``mean((‖∇ν‖ − 1)²)`` as in the reference. ``"none"`` disables it, as acme's
offline mode does.

Defaults and deviations
-----------------------
* γ 0.99, ν Adam lr 1e-3, actor Adam lr 1e-5, batch 256 (capped at the data size), gradient
  penalty 10, orthogonal regularisation 1e-4: the reference's values.
* Updates: 10,000 (the paper's Appendix G budget for imitation baselines; the reference
  trains online for far longer). Minibatches are drawn uniformly with replacement.
* States are standardised with the expert mean and std (the reference does this too).
* Readout: argmax of the actor's logits (deterministic evaluation); the returned
  :class:`~ckil.policies.MLPPolicy` is the actor.
* Final checkpoint; no model selection.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ckil.algorithms.base import Learner, TrainingLog, batch_indices, obs_stats, option, train_loop
from ckil.data.transitions import Transitions
from ckil.policies import MLPPolicy, build_mlp

__all__ = [
    "ValueDICE",
    "ValueDICEConfig",
    "actor_action_vector",
    "orthogonal_regularization",
    "valuedice_objective",
]


@dataclass(frozen=True)
class ValueDICEConfig:
    nu_hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the ν network")
    actor_hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the actor")
    nu_lr: float = option(1e-3, "Adam learning rate of ν", low=0, low_open=True)
    actor_lr: float = option(1e-5, "Adam learning rate of the actor", low=0, low_open=True)
    gamma: float = option(0.99, "discount factor", low=0, high=1, low_open=True)
    batch_size: int = option(256, "minibatch size (capped at the number of transitions)", low=1)
    steps: int = option(10_000, "number of gradient updates", low=1)
    gumbel_temperature: float = option(
        1.0, "temperature of the Gumbel-softmax relaxed actor action", low=0, low_open=True
    )
    gumbel_hard: bool = option(
        True, "feed ν a straight-through one-hot sample of the actor's action (not the soft one)"
    )
    grad_penalty: float = option(10.0, "coefficient of ν's gradient penalty", low=0)
    grad_penalty_mode: str = option(
        "interpolate",
        "gradient penalty offline: interpolate expert and actor actions, or none",
        choices=("interpolate", "none"),
    )
    orth_reg: float = option(1e-4, "orthogonal regularisation of the actor", low=0)
    normalize_obs: bool = option(True, "standardise states with the expert mean and std")
    log_every: int = option(100, "log the loss every this many updates", low=1)
    seed: int = option(0, "seed for initialisation and minibatch sampling", low=0)


def valuedice_objective(nu_expert: Any, nu_next: Any, nu_init: Any, gamma: float) -> Any:
    """J = log mean exp(ν(s,a_E) − γ ν(s',a'_π)) − (1 − γ) mean ν(s0, a0_π) (1-D tensors)."""
    import math

    import torch

    diff = nu_expert - gamma * nu_next
    nonlinear = torch.logsumexp(diff, dim=0) - math.log(diff.shape[0])
    return nonlinear - (1.0 - gamma) * nu_init.mean()


def actor_action_vector(logits: Any, temperature: float, hard: bool) -> Any:
    """The actor's action as ν sees it: a Gumbel-softmax sample of ``softmax(logits)``.

    ``hard``: straight-through, i.e. the forward value is the one-hot of the sampled action
    (indistinguishable in form from an expert action) and the gradient is the relaxed
    sample's. Otherwise the relaxed sample itself."""
    import torch.nn.functional as F

    return F.gumbel_softmax(logits, tau=temperature, hard=hard)


def orthogonal_regularization(layers: list[Any], coef: float) -> Any:
    """coef · Σ_layers Σ_{i≠j} (W Wᵀ)_{ij}² over the given Linear layers."""
    import torch

    total = torch.zeros(())
    for layer in layers:
        w = layer.weight
        prod = w @ w.T
        off = prod * (1.0 - torch.eye(prod.shape[0]))
        total = total + (off**2).sum()
    return coef * total


def _orthogonal_init(net: Any) -> None:
    import torch
    from torch import nn

    for m in net.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            with torch.no_grad():
                m.bias.zero_()


class ValueDICE(Learner):
    name = "valuedice"
    Config = ValueDICEConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "reference_code": {"nu_hidden": (256, 256), "actor_hidden": (256, 256)}
    }

    def _fit(
        self, data: Transitions, rng: np.random.Generator, progress: bool
    ) -> tuple[Any, TrainingLog]:
        import torch
        import torch.nn.functional as F
        from torch import nn

        c: ValueDICEConfig = self.config
        d, k = data.obs_dim, data.n_actions
        mean, std = obs_stats(data.states) if c.normalize_obs else (np.zeros(d), np.ones(d))
        actor = MLPPolicy(d, k, c.actor_hidden, "relu", mean, std)
        _orthogonal_init(actor.net)
        nu = build_mlp(d + 1 + k, 1, c.nu_hidden, "relu")
        _orthogonal_init(nu)

        # Rows: every expert transition, then one absorbing -> absorbing row per terminal.
        n_term = int(data.terminated.sum())
        zeros_s = np.zeros((n_term, d))
        s_raw = np.concatenate([data.states, zeros_s])
        s2_raw = np.concatenate([data.next_states, zeros_s])
        abs_s = np.concatenate([np.zeros(len(data), bool), np.ones(n_term, bool)])
        abs_s2 = np.concatenate([data.terminated, np.ones(n_term, bool)])
        a_e = np.concatenate([data.actions, np.zeros(n_term, np.int64)])
        has_a2 = np.concatenate([data.has_next_action, np.zeros(n_term, bool)])
        a2_e = np.concatenate([np.maximum(data.next_actions, 0), np.zeros(n_term, np.int64)])

        def tt(x: np.ndarray) -> Any:
            return torch.as_tensor(x, dtype=torch.float32)

        s_t, s2_t = tt(s_raw), tt(s2_raw)
        live_s, live_s2 = tt(~abs_s)[:, None], tt(~abs_s2)[:, None]
        flag_s, flag_s2 = 1.0 - live_s, 1.0 - live_s2
        onehot_e = F.one_hot(torch.as_tensor(a_e), k).float() * live_s
        onehot_e2 = F.one_hot(torch.as_tensor(a2_e), k).float() * live_s2
        known_a2 = tt(has_a2 & ~abs_s2)[:, None]

        def nu_in(s: Any, live: Any, flag: Any, a_vec: Any) -> Any:
            # Absorbing rows: zero state, indicator 1, zero action.
            return torch.cat([actor.normalize(s) * live, flag, a_vec * live], dim=1)

        nu_opt = torch.optim.Adam(nu.parameters(), lr=c.nu_lr)
        actor_opt = torch.optim.Adam(actor.net.parameters(), lr=c.actor_lr)
        hidden_layers = [m for m in actor.net if isinstance(m, nn.Linear)][:-1]
        nu_params = list(nu.parameters())
        actor_params = list(actor.net.parameters())
        n_rows = s_t.shape[0]

        def relaxed(s: Any) -> Any:
            return actor_action_vector(actor.logits_t(s), c.gumbel_temperature, c.gumbel_hard)

        def step(t: int) -> dict[str, float]:
            idx = torch.as_tensor(batch_indices(rng, n_rows, c.batch_size))
            s, s2 = s_t[idx], s2_t[idx]
            ls, ls2, fs, fs2 = live_s[idx], live_s2[idx], flag_s[idx], flag_s2[idx]
            a_pi0 = relaxed(s)
            a_pi2 = relaxed(s2)
            x_e = nu_in(s, ls, fs, onehot_e[idx])
            x_next = nu_in(s2, ls2, fs2, a_pi2)
            x_init = nu_in(s, ls, fs, a_pi0)
            j = valuedice_objective(
                nu(x_e).squeeze(1), nu(x_next).squeeze(1), nu(x_init).squeeze(1), c.gamma
            )
            terms = {"J": j}
            nu_loss = j
            if c.grad_penalty_mode == "interpolate" and c.grad_penalty > 0:
                kn = known_a2[idx]
                a2_ref = onehot_e2[idx] * kn + a_pi2.detach() * (1.0 - kn)
                alpha = torch.rand(s.shape[0], 1)
                x_pi = nu_in(s, ls, fs, a_pi0.detach())
                x_pi2 = nu_in(s2, ls2, fs2, a_pi2.detach())
                inter = torch.cat(
                    [
                        alpha * x_e.detach() + (1 - alpha) * x_pi,
                        alpha * nu_in(s2, ls2, fs2, a2_ref) + (1 - alpha) * x_pi2,
                    ]
                ).requires_grad_(True)
                (g,) = torch.autograd.grad(nu(inter).sum(), inter, create_graph=True)
                gp = ((torch.linalg.norm(g + 1e-8, dim=1) - 1.0) ** 2).mean()
                terms["grad_penalty"] = gp
                nu_loss = nu_loss + c.grad_penalty * gp
            orth = orthogonal_regularization(hidden_layers, c.orth_reg)
            actor_loss = -j + orth
            terms["orth_reg"] = orth
            nu_grads = torch.autograd.grad(nu_loss, nu_params, retain_graph=True)
            actor_grads = torch.autograd.grad(actor_loss, actor_params)
            for p, g_ in zip(nu_params, nu_grads, strict=True):
                p.grad = g_
            for p, g_ in zip(actor_params, actor_grads, strict=True):
                p.grad = g_
            nu_opt.step()
            actor_opt.step()
            return {key: float(v.item()) for key, v in terms.items()}

        log = train_loop(self.name, c.steps, step, log_every=c.log_every, progress=progress)
        log.info["absorbing_transitions"] = n_term
        return actor, log
