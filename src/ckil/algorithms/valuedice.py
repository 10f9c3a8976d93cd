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
  uses 256. The default follows the paper (it is also several times cheaper on CPU;
  docs/results/training_speed.md); the ``reference_code`` preset sets 2 x 256. The paper
  also mentions two more 64-unit layers after the action is merged into ν; ckil's ν takes
  the action at its input, as the reference code does.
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
W Wᵀ, the reference's form). Both gradients come from one backward pass: the actor's
actions enter ν through a gradient reversal (:func:`reverse_grad`). The reference computes
the log-mean-exp through a stop-gradient softmax-weighted mean, which has the same
gradient; ckil logs the true J.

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
* Updates: 495,000, the reference code's budget (google-research ``value_dice/train_eval.py``
  defaults: 1e5 environment steps, 5 updates per step from step 1,000 on, i.e.
  99,001 x 5 = 495,005, rounded). The CKIL paper's Appendix G budget for the imitation baselines, 10,000
  updates, is the ``ckil_paper`` preset; it was the default until the convergence check
  (docs/results/convergence.md) found ValueDICE still improving there (CartPole, tau = 3:
  69 -> 137 from 10k to 20k updates, every repeat up). Minibatches are drawn uniformly with
  replacement.
* States are standardised with the expert mean and std (the reference does this too).
* Readout: argmax of the actor's logits (deterministic evaluation); the returned
  :class:`~ckil.policies.MLPPolicy` is the actor.
* Final checkpoint; no model selection.
* Batched runs: each run draws its own minibatches, Gumbel noise and interpolation weights
  from its own generators. A run with fewer rows than the minibatch (transitions plus
  absorbing rows) draws all it has, min(256, n), as it would alone; its batch is padded to
  the cell's largest and the padding is masked out of every mean and of the log-mean-exp
  (a ragged batch, ``ckil.algorithms.engine``), so small data sets of different sizes still
  train in one batched model.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ckil.algorithms.base import Learner, RunConfig, option
from ckil.algorithms.engine import (
    Batch,
    MLPRuns,
    RunData,
    Runs,
    StackedMLP,
    adam,
    masked_mean,
)
from ckil.data.transitions import Transitions
from ckil.policies import MLPPolicy, build_mlp

__all__ = [
    "ValueDICE",
    "ValueDICEConfig",
    "actor_action_vector",
    "orthogonal_regularization",
    "reverse_grad",
    "valuedice_objective",
]


@dataclass(frozen=True)
class ValueDICEConfig(RunConfig):
    nu_hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the ν network")
    actor_hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the actor")
    nu_lr: float = option(1e-3, "Adam learning rate of ν", low=0, low_open=True)
    actor_lr: float = option(1e-5, "Adam learning rate of the actor", low=0, low_open=True)
    gamma: float = option(0.99, "discount factor", low=0, high=1, low_open=True)
    batch_size: int = option(256, "minibatch size (capped at the number of transitions)", low=1)
    steps: int = option(495_000, "number of gradient updates (the reference code's budget)", low=1)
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


def valuedice_objective(
    nu_expert: Tensor, nu_next: Tensor, nu_init: Tensor, gamma: float, mask: Tensor | None = None
) -> Tensor:
    """J = log mean exp(ν(s,a_E) − γ ν(s',a'_π)) − (1 − γ) mean ν(s0, a0_π), the means over
    the last (batch) axis: ``(R, B)`` inputs give ``(R,)``. ``mask`` (``(R, B)``, a ragged
    batch's): only the rows it marks count."""
    diff = nu_expert - gamma * nu_next
    if mask is None:
        nonlinear = torch.logsumexp(diff, dim=-1) - math.log(diff.shape[-1])
    else:
        kept = diff.masked_fill(mask == 0, -math.inf)
        nonlinear = torch.logsumexp(kept, dim=-1) - torch.log(mask.sum(dim=-1))
    return nonlinear - (1.0 - gamma) * masked_mean(nu_init, mask)


def actor_action_vector(
    logits: Tensor,
    temperature: float,
    hard: bool,
    exponential: Callable[[Sequence[int]], Tensor] | None = None,
) -> Tensor:
    """The actor's action as ν sees it: a Gumbel-softmax sample of ``softmax(logits)``,
    ``softmax((logits + g) / temperature)`` with g = −log E, E ~ Exp(1) drawn by
    ``exponential(shape)`` for the shape without the run axis (default: torch's global
    generator, as ``torch.nn.functional.gumbel_softmax``).

    ``hard``: straight-through, i.e. the forward value is the one-hot of the sampled action
    (indistinguishable in form from an expert action) and the gradient is the relaxed
    sample's. Otherwise the relaxed sample itself."""
    if exponential is None:
        return F.gumbel_softmax(logits, tau=temperature, hard=hard)
    gumbels = -exponential(logits.shape[1:]).log()
    soft = torch.softmax((logits + gumbels) / temperature, dim=-1)
    if not hard:
        return soft
    one_hot = F.one_hot(soft.argmax(dim=-1), soft.shape[-1]).to(soft.dtype)
    return one_hot - soft.detach() + soft


def orthogonal_regularization(weights: Sequence[Tensor], coef: float) -> Tensor:
    """coef · Σ_layers Σ_{i≠j} (W Wᵀ)_{ij}² over the given weight matrices, per run:
    ``(R, out, in)`` weights give ``(R,)`` (``(out, in)`` weights a scalar)."""
    total: Tensor | None = None
    for w in weights:
        prod = w @ w.transpose(-1, -2)
        off = prod * (1.0 - torch.eye(prod.shape[-1]))
        term = (off**2).sum(dim=(-1, -2))
        total = term if total is None else total + term
    assert total is not None
    return coef * total


class _ReverseGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: Tensor) -> Tensor:
        return x.view_as(x)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> Tensor:
        return -grad


def reverse_grad(x: Tensor) -> Tensor:
    """``x`` in the forward pass; the negated gradient in the backward pass.

    ValueDICE is a min-max game. ν minimises J + penalty and the actor maximises J, and the
    actor reaches J only through the actions it feeds ν. Passing those actions through this
    function makes one backward pass of ν's loss + the actor's regulariser give both players
    their own gradients. They are bitwise the gradients of two separate passes, one per
    player (negation is exact; ``tests/algorithms/test_valuedice.py`` checks it), but ν's
    graph is walked once instead of twice.
    """
    out: Tensor = _ReverseGrad.apply(x)
    return out


def _orthogonal_init(net: nn.Module) -> None:
    for m in net.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            with torch.no_grad():
                m.bias.zero_()


@dataclass
class ValueDICEState:
    actor: StackedMLP
    nu: StackedMLP
    actor_opt: torch.optim.Optimizer
    nu_opt: torch.optim.Optimizer
    data: RunData
    mlp: MLPRuns
    runs: Runs
    cfg: ValueDICEConfig


def _rows(data: Transitions, mlp: MLPRuns, r: int) -> dict[str, Tensor]:
    """Every expert transition, then one absorbing -> absorbing row per terminal."""
    d, k = data.obs_dim, data.n_actions
    n_term = int(data.terminated.sum())
    zeros_s = np.zeros((n_term, d))
    s_raw = np.concatenate([data.states, zeros_s])
    s2_raw = np.concatenate([data.next_states, zeros_s])
    abs_s = np.concatenate([np.zeros(len(data), bool), np.ones(n_term, bool)])
    abs_s2 = np.concatenate([data.terminated, np.ones(n_term, bool)])
    a_e = np.concatenate([data.actions, np.zeros(n_term, np.int64)])
    has_a2 = np.concatenate([data.has_next_action, np.zeros(n_term, bool)])
    a2_e = np.concatenate([np.maximum(data.next_actions, 0), np.zeros(n_term, np.int64)])
    live_s = torch.as_tensor(~abs_s, dtype=torch.float32)[:, None]
    live_s2 = torch.as_tensor(~abs_s2, dtype=torch.float32)[:, None]
    sn, sn2 = mlp.normalized(r, s_raw), mlp.normalized(r, s2_raw)
    return {
        "sn": sn,  # actor input (absorbing rows too; their action is masked out below)
        "sn2": sn2,
        "live": live_s,
        "live2": live_s2,
        "onehot": F.one_hot(torch.as_tensor(a_e), k).float() * live_s,
        "onehot2": F.one_hot(torch.as_tensor(a2_e), k).float() * live_s2,
        "known2": torch.as_tensor(has_a2 & ~abs_s2, dtype=torch.float32)[:, None],
    }


def _nu_in(sn: Tensor, live: Tensor, a_vec: Tensor) -> Tensor:
    # Absorbing rows: zero state, indicator 1, zero action.
    return torch.cat([sn * live, 1.0 - live, a_vec * live], dim=-1)


class ValueDICE(Learner[ValueDICEConfig, ValueDICEState]):
    name = "valuedice"
    Config = ValueDICEConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "reference_code": {"nu_hidden": (256, 256), "actor_hidden": (256, 256)},
        # the CKIL paper's Appendix G budget for the imitation baselines
        "ckil_paper": {"steps": 10_000},
    }
    batchable = True
    ragged = True  # runs smaller than the minibatch batch with the others (masked)

    def init_state(
        self, data: Sequence[Transitions], cfg: ValueDICEConfig, runs: Runs
    ) -> ValueDICEState:
        d, k = data[0].obs_dim, data[0].n_actions

        def nets() -> tuple[nn.Module, nn.Module]:
            actor = build_mlp(d, k, cfg.actor_hidden, "relu")
            _orthogonal_init(actor)
            nu = build_mlp(d + 1 + k, 1, cfg.nu_hidden, "relu")
            _orthogonal_init(nu)
            return actor, nu

        built = runs.build(nets)
        actor = StackedMLP.from_modules([b[0] for b in built], "relu")
        nu = StackedMLP.from_modules([b[1] for b in built], "relu")
        mlp = MLPRuns.from_net(actor, data, standardize=cfg.normalize_obs)
        rows = RunData.stack([_rows(t, mlp, r) for r, t in enumerate(data)])
        runs.info("absorbing_transitions", [int(t.terminated.sum()) for t in data])
        return ValueDICEState(
            actor,
            nu,
            adam(actor.parameters(), lr=cfg.actor_lr),
            adam(nu.parameters(), lr=cfg.nu_lr),
            rows,
            mlp,
            runs,
            cfg,
        )

    def update(self, state: ValueDICEState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        assert batch is not None
        terms, nu_loss, orth = self.objective(state, batch)
        # One backward pass for both players (see reverse_grad): ν gets the gradient of
        # J + penalty, the actor that of -J + orthogonal regularisation.
        params = state.nu.parameters() + state.actor.parameters()
        grads = torch.autograd.grad((nu_loss + orth).sum(), params)
        for p, g_ in zip(params, grads, strict=True):
            p.grad = g_
        state.nu_opt.step()
        state.actor_opt.step()
        return terms

    def objective(
        self, state: ValueDICEState, batch: Batch
    ) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """The logged terms, ν's loss J + ``grad_penalty`` · GP and the actor's orthogonal
        regulariser on one minibatch, per run. The actor's actions enter ν through
        :func:`reverse_grad`, so the actor's gradient of ν's loss is that of -J."""
        c, runs, nu = state.cfg, state.runs, state.nu
        mask = batch.get("mask")  # a ragged batch: the rows each run really drew
        rows = None if mask is None else [int(n) for n in mask.sum(dim=1)]

        def exponential(shape: Sequence[int]) -> Tensor:
            return runs.exponential(shape, rows)

        def relaxed(sn: Tensor) -> Tensor:
            return actor_action_vector(
                state.actor(sn), c.gumbel_temperature, c.gumbel_hard, exponential
            )

        sn, sn2, ls, ls2 = batch["sn"], batch["sn2"], batch["live"], batch["live2"]
        a_pi0 = relaxed(sn)
        a_pi2 = relaxed(sn2)
        x_e = _nu_in(sn, ls, batch["onehot"])
        x_next = _nu_in(sn2, ls2, reverse_grad(a_pi2))
        x_init = _nu_in(sn, ls, reverse_grad(a_pi0))
        j = valuedice_objective(
            nu(x_e).squeeze(-1), nu(x_next).squeeze(-1), nu(x_init).squeeze(-1), c.gamma, mask
        )
        terms = {"J": j}
        nu_loss = j
        if c.grad_penalty_mode == "interpolate" and c.grad_penalty > 0:
            kn = batch["known2"]
            a2_ref = batch["onehot2"] * kn + a_pi2.detach() * (1.0 - kn)
            alpha = runs.rand((sn.shape[1], 1), rows)
            x_pi = _nu_in(sn, ls, a_pi0.detach())
            x_pi2 = _nu_in(sn2, ls2, a_pi2.detach())
            inter = torch.cat(
                [
                    alpha * x_e.detach() + (1 - alpha) * x_pi,
                    alpha * _nu_in(sn2, ls2, a2_ref) + (1 - alpha) * x_pi2,
                ],
                dim=1,
            ).requires_grad_(True)
            (g,) = torch.autograd.grad(nu(inter).sum(), inter, create_graph=True)
            both = None if mask is None else torch.cat([mask, mask], dim=1)
            gp = masked_mean((torch.linalg.norm(g + 1e-8, dim=-1) - 1.0) ** 2, both)
            terms["grad_penalty"] = gp
            nu_loss = nu_loss + c.grad_penalty * gp
        orth = orthogonal_regularization(state.actor.weights[:-1], c.orth_reg)
        terms["orth_reg"] = orth
        return terms, nu_loss, orth

    def policies(self, state: ValueDICEState, cfg: ValueDICEConfig) -> list[MLPPolicy]:
        return state.mlp.policies()
