"""DSFN: deep successor feature networks for batch apprenticeship learning
(Lee, Srinivasan & Doshi-Velez 2019).

Abbeel & Ng's max-margin apprenticeship loop, made batch and deep:

1. **Features by BC pre-training.** A tanh trunk 128 -> 64 gives φ(s) (the 64-unit layer);
   a policy head (128 tanh -> n_actions) and a next-state head (128 tanh -> d) sit on it.
   Loss 0.7·CE(a) + 1.0·MSE(s'), the reference's weights (s' is standardised like s).
   Then φ(s, a) = [φ(s), one-hot(a)] and the trunk is frozen.
2. **Expert feature expectation** (:func:`expert_feature_expectation`):
   μ_E = (1 − γ) · mean over episodes of Σ_t γ^t φ(s_t, a_t), γ = 0.99, using
   ``Transitions.episode`` and ``timestep``.
3. **Successor features of a policy π_j**, learnt by TD on the expert transitions
   (:func:`successor_td_loss`): ‖μ(s,a) − sg[(1−γ)φ(s,a) + γ(1−d) Σ_a' π_j(a'|s') μ̄(s',a')]‖²
   with a 2 x 64 network μ(s) -> (n_actions, p) and a target network μ̄. Its feature
   expectation is μ_j = mean over the initial states s0 of Σ_a π_j(a|s0) μ(s0, a).
4. **Max-margin weights** (:func:`max_margin_weights`): max t s.t. wᵀμ_E ≥ wᵀμ_j + t for
   all j, ‖w‖₂ ≤ 1. Solved through its dual, the minimum-norm point of the convex hull of
   {μ_E − μ_j} (a simplex-constrained QP with at most ``rounds + 1`` variables, scipy SLSQP):
   w = v*/‖v*‖, t = ‖v*‖. The loop stops when t ≤ ``margin_tol``.
5. **New policy** π_j: batch DQN on the expert transitions with reward r = (1 − γ)·wᵀφ(s, a)
   (:func:`dqn_td_loss`), 2 x 64 ELU, Adam 3e-4, batch 64, target network, greedy readout.
6. **Output**: the last policy (default) or the DQN policy whose μ_j is closest to μ_E
   (``output="closest"``). Not the mixture: Abbeel & Ng's mixture picks one π_j per
   *episode* with the dual weights λ; that is not a Markov policy, so it has no per-state
   action probabilities and cannot be saved as a ckil policy, and a per-state mixture of the
   π_j's action probabilities is a different policy whose feature expectation is not Σλ_jμ_j.
   "Closest" is the single policy that best matches μ_E by the loop's own criterion, computed
   from the training data alone.

Choices and deviations
----------------------
* π_0 is the uniform policy (Abbeel & Ng); ``initial_policy="bc"`` uses the pre-trained
  policy head instead.
* Feature expectations, successor features and rewards are in units of (1 − γ) (discounted
  averages, not sums). The max-margin solution and the greedy policies are unchanged by this
  scaling; it keeps the regression targets O(1).
* Subsampled data: μ_E weights each kept step by its gap to the next kept step of its
  episode (the last by the median gap), and the discount and "initial state" are taken
  from the first kept step of each episode.
* Target networks (absent in the reference: a known bug, not reproduced) for the successor
  features and the DQN, copied every ``target_update`` updates (a choice; 100).
* The reference's other known bugs are not reproduced: there is no unused hidden layer, and
  the number of actions comes from the data, not a constant.
* Losses are plain mean-squared errors; the DQN uses a plain MSE, not Huber.
* Networks: the successor and DQN networks use ELU (the paper's common 2 x 64 choice; the
  appendix does not name their activation); the feature network is tanh (appendix).
* Step counts. The reference (``paper`` preset) trains the features 50,000 steps, each
  successor-feature fit 50,000 steps (batch 32) and each DQN 30,000 steps, for up to 10
  rounds: about 900,000 updates. The default budget is 5,000 pre-training steps, 2,000
  successor-feature steps per policy and 3,000 DQN steps per round for up to 5 rounds
  (about 32,000 updates; docs/results/training_speed.md has measured times).
* Stages (the engine's named phases): ``features``, then ``successor_features_0``, and per
  round j ``dqn_j`` and ``successor_features_j``; the max-margin solution runs between them.
  Runs are not batched (``fit_many`` fits them one after another): each run's loop stops
  after its own number of rounds, and the max-margin QP between stages is per run.
* All learning rates 3e-4 (the paper's Appendix G; the design card lists 1e-3 for the
  successor features).
* Observations are standardised with the data's mean and std (``normalize_obs``).
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ckil.algorithms.base import Learner, RunConfig, obs_stats, option
from ckil.algorithms.engine import Batch, RunData, Runs, Stage, adam
from ckil.data.transitions import Transitions
from ckil.errors import DivergenceError
from ckil.policies import MLPPolicy, build_mlp

__all__ = [
    "DSFN",
    "DSFNConfig",
    "dqn_td_loss",
    "expert_feature_expectation",
    "max_margin_weights",
    "successor_td_loss",
]


@dataclass(frozen=True)
class DSFNConfig(RunConfig):
    gamma: float = option(0.99, "discount factor", low=0, high=1, low_open=True)
    rounds: int = option(5, "maximum number of max-margin rounds (DQN policies)", low=1)
    margin_tol: float = option(1e-3, "stop when the max-margin value t is at most this", low=0)
    pretrain_steps: int = option(5_000, "feature (BC) pre-training updates", low=1)
    pretrain_lr: float = option(
        3e-4, "Adam learning rate of the feature network", low=0, low_open=True
    )
    pretrain_batch: int = option(64, "minibatch size of the feature pre-training", low=1)
    ce_weight: float = option(0.7, "weight of the action cross-entropy in pre-training", low=0)
    mse_weight: float = option(1.0, "weight of the next-state MSE in pre-training", low=0)
    sf_steps: int = option(2_000, "successor-feature TD updates per policy", low=1)
    sf_lr: float = option(
        3e-4, "Adam learning rate of the successor features", low=0, low_open=True
    )
    sf_batch: int = option(32, "minibatch size of the successor-feature TD", low=1)
    sf_hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the successor network")
    dqn_steps: int = option(3_000, "DQN updates per round", low=1)
    dqn_lr: float = option(3e-4, "Adam learning rate of the DQN", low=0, low_open=True)
    dqn_batch: int = option(64, "minibatch size of the DQN", low=1)
    dqn_hidden: tuple[int, ...] = option((64, 64), "hidden layer sizes of the DQN")
    target_update: int = option(100, "copy target networks every this many updates", low=1)
    initial_policy: str = option("uniform", "the first policy π_0", choices=("uniform", "bc"))
    output: str = option("last", "which DQN policy is returned", choices=("last", "closest"))
    temperature: float = option(
        0.01,
        "soft-max temperature of the returned Q readout (stochastic evaluation only)",
        low=0,
        low_open=True,
    )
    normalize_obs: bool = option(True, "standardise observations with the data's mean and std")
    log_every: int = option(100, "log the losses every this many updates", low=1)


# ----------------------------------------------------------------- the maths, as functions
def expert_feature_expectation(
    phi_sa: np.ndarray, episode: np.ndarray, timestep: np.ndarray, gamma: float
) -> np.ndarray:
    """μ_E = (1 − γ) · mean over episodes of Σ_t γ^(t − t0) w_t φ(s_t, a_t).

    ``t0`` is the first kept step of the episode and ``w_t`` the gap to the next kept step
    (1 without subsampling; the last step gets the episode's median gap).
    """
    total = np.zeros(phi_sa.shape[1])
    episodes = np.unique(episode)
    for e in episodes:
        rows = np.flatnonzero(episode == e)
        rows = rows[np.argsort(timestep[rows])]
        t = timestep[rows].astype(np.float64)
        gaps = np.diff(t)
        w = np.append(gaps, np.median(gaps) if gaps.size else 1.0)
        total += ((gamma ** (t - t[0])) * w) @ phi_sa[rows]
    return (1.0 - gamma) * total / len(episodes)


def successor_td_loss(
    mu_sa: Tensor, phi_sa: Tensor, mu_next: Tensor, pi_next: Tensor, done: Tensor, gamma: float
) -> Tensor:
    """mean ‖μ(s,a) − [(1−γ)φ(s,a) + γ(1−d) Σ_a' π(a'|s') μ̄(s',a')]‖² / p.

    ``mu_sa``: (B, p); ``phi_sa``: (B, p); ``mu_next``: (B, K, p) target-network successor
    features at s'; ``pi_next``: (B, K) action probabilities at s'; ``done``: (B,) 0/1.
    """
    boot = (pi_next[:, :, None] * mu_next).sum(dim=1)
    target = (1.0 - gamma) * phi_sa + gamma * (1.0 - done)[:, None] * boot
    return ((mu_sa - target.detach()) ** 2).mean()


def dqn_td_loss(q_sa: Tensor, reward: Tensor, q_next: Tensor, done: Tensor, gamma: float) -> Tensor:
    """mean (Q(s,a) − [r + γ(1−d) max_a' Q̄(s',a')])²; ``q_next`` from the target network."""
    target = reward + gamma * (1.0 - done) * q_next.max(dim=1).values
    return ((q_sa - target.detach()) ** 2).mean()


def max_margin_weights(mu_e: np.ndarray, mus: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Solve max t s.t. wᵀμ_E ≥ wᵀμ_j + t (all j), ‖w‖ ≤ 1, through its dual.

    The dual is the minimum-norm point v* = Σ λ_j (μ_E − μ_j) over the simplex λ. Returns
    ``(w, t, lambda)`` with w = v*/‖v*‖ and t = ‖v*‖ (w = 0, t = 0 when μ_E is in the hull
    of the μ_j, where no separating direction exists).
    """
    from scipy.optimize import minimize

    diffs = np.asarray(mu_e, np.float64)[None, :] - np.asarray(mus, np.float64)
    m = diffs.shape[0]
    gram = diffs @ diffs.T
    lam0 = np.full(m, 1.0 / m)
    if m == 1:
        lam = lam0
    else:
        res = minimize(
            lambda lam: float(lam @ gram @ lam),
            lam0,
            jac=lambda lam: 2.0 * gram @ lam,
            method="SLSQP",
            bounds=[(0.0, 1.0)] * m,
            constraints=[{"type": "eq", "fun": lambda lam: lam.sum() - 1.0}],
            options={"ftol": 1e-12, "maxiter": 500},
        )
        lam = np.clip(res.x, 0.0, None)
        lam = lam / lam.sum()
    v = lam @ diffs
    t = float(np.linalg.norm(v))
    w = v / t if t > 1e-12 else np.zeros_like(v)
    return w, t, lam


# ----------------------------------------------------------------------------- learner
class _FeatureNet(nn.Module):
    """tanh trunk -> φ(s); policy and next-state heads on φ(s)."""

    def __init__(self, d: int, k: int) -> None:
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(d, 128), nn.Tanh(), nn.Linear(128, 64), nn.Tanh())
        self.policy_head = nn.Sequential(nn.Linear(64, 128), nn.Tanh(), nn.Linear(128, k))
        self.next_head = nn.Sequential(nn.Linear(64, 128), nn.Tanh(), nn.Linear(128, d))


@dataclass
class _TD:
    """The network a TD stage trains, its target copy and optimiser, and the stage's inputs."""

    net: nn.Module
    target: nn.Module
    opt: torch.optim.Optimizer
    pi_next: Tensor | None = None  # successor features: π_j(·|s') over the data
    reward: Tensor | None = None  # DQN: (1 − γ) wᵀφ(s, a)


@dataclass
class DSFNState:
    cfg: DSFNConfig
    runs: Runs
    data: RunData
    mean: np.ndarray
    std: np.ndarray
    s: Tensor
    s2: Tensor
    a: Tensor
    done: Tensor
    feat: _FeatureNet
    feat_opt: torch.optim.Optimizer
    n_actions: int
    phi_sa: Tensor = field(default_factory=lambda: torch.zeros(0))
    trans: Transitions | None = None
    td: _TD | None = None
    td_name: str = "td"
    nets: list[nn.Module] = field(default_factory=list)
    chosen: int = 0


class DSFN(Learner[DSFNConfig, DSFNState]):
    name = "dsfn"
    Config = DSFNConfig
    checkpointable = False
    not_checkpointable_reason = (
        "its max-margin loop computes between stages from what the previous stage trained, "
        "and that computation is not part of a saved state; train it without a checkpoint"
    )
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {
            "rounds": 10,
            "pretrain_steps": 50_000,
            "sf_steps": 50_000,
            "dqn_steps": 30_000,
        }
    }

    def init_state(self, data: Sequence[Transitions], cfg: DSFNConfig, runs: Runs) -> DSFNState:
        if len(data) != 1:
            raise ValueError("dsfn trains one run at a time")
        t = data[0]
        d, k = t.obs_dim, t.n_actions
        mean, std = obs_stats(t.states) if cfg.normalize_obs else (np.zeros(d), np.ones(d))
        mean_t = torch.as_tensor(mean, dtype=torch.float32)
        std_t = torch.as_tensor(std, dtype=torch.float32)
        s = (torch.as_tensor(t.states, dtype=torch.float32) - mean_t) / std_t
        s2 = (torch.as_tensor(t.next_states, dtype=torch.float32) - mean_t) / std_t
        a = torch.as_tensor(t.actions, dtype=torch.long)
        done = torch.as_tensor(t.terminated, dtype=torch.float32)
        (feat,) = runs.build(lambda: _FeatureNet(d, k))
        rows = RunData.stack([{"i": torch.arange(len(t))}])
        opt = adam(feat.parameters(), lr=cfg.pretrain_lr)
        return DSFNState(cfg, runs, rows, mean, std, s, s2, a, done, feat, opt, k, trans=t)

    def _new_td(self, state: DSFNState, out: int, hidden: tuple[int, ...], lr: float) -> _TD:
        (net,) = state.runs.build(lambda: build_mlp(state.s.shape[1], out, hidden, "elu"))
        return _TD(net, copy.deepcopy(net), adam(net.parameters(), lr=lr))

    # ------------------------------------------------------------------ updates
    def update(self, state: DSFNState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One feature pre-training step: 0.7·CE(a) + 1.0·MSE(s')."""
        assert batch is not None
        c, idx = state.cfg, batch["i"][0]
        h = state.feat.trunk(state.s[idx])
        ce = F.cross_entropy(state.feat.policy_head(h), state.a[idx])
        mse = F.mse_loss(state.feat.next_head(h), state.s2[idx])
        loss = c.ce_weight * ce + c.mse_weight * mse
        state.feat_opt.zero_grad()
        loss.backward()
        state.feat_opt.step()
        return {"pretrain_ce": ce[None], "pretrain_mse": mse[None]}

    def sf_update(self, state: DSFNState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One successor-feature TD step for the current policy."""
        td = state.td
        assert batch is not None and td is not None and td.pi_next is not None
        c, idx, k, pi_next = state.cfg, batch["i"][0], state.n_actions, td.pi_next
        p = state.phi_sa.shape[1]
        mu_sa = td.net(state.s[idx]).view(-1, k, p)[torch.arange(idx.shape[0]), state.a[idx]]
        with torch.no_grad():
            mu_next = td.target(state.s2[idx]).view(-1, k, p)
        loss = successor_td_loss(
            mu_sa, state.phi_sa[idx], mu_next, pi_next[idx], state.done[idx], c.gamma
        )
        return self._td_step(state, td, loss, step)

    def dqn_update(self, state: DSFNState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One batch-DQN step on the implied reward."""
        td = state.td
        assert batch is not None and td is not None and td.reward is not None
        c, idx, reward = state.cfg, batch["i"][0], td.reward
        q_sa = td.net(state.s[idx]).gather(1, state.a[idx, None]).squeeze(1)
        with torch.no_grad():
            q_next = td.target(state.s2[idx])
        loss = dqn_td_loss(q_sa, reward[idx], q_next, state.done[idx], c.gamma)
        return self._td_step(state, td, loss, step)

    @staticmethod
    def _td_step(state: DSFNState, td: _TD, loss: Tensor, step: int) -> dict[str, Tensor]:
        """The optimiser step of a TD stage and its target sync every ``target_update``."""
        td.opt.zero_grad()
        loss.backward()
        td.opt.step()
        if (step + 1) % state.cfg.target_update == 0:
            td.target.load_state_dict(td.net.state_dict())
        return {state.td_name: loss[None]}

    # ------------------------------------------------------------------- stages
    def stages(self, state: DSFNState, cfg: DSFNConfig) -> Iterator[Stage[DSFNState]]:
        log = state.runs.logs[0]
        # 1. Features by BC pre-training.
        yield Stage("features", cfg.pretrain_steps, self.update, state.data, cfg.pretrain_batch)
        k, s, s2, a = state.n_actions, state.s, state.s2, state.a
        with torch.no_grad():
            phi_s = state.feat.trunk(s)
            state.phi_sa = torch.cat([phi_s, F.one_hot(a, k).float()], dim=1)
            bc_probs_next = torch.softmax(state.feat.policy_head(state.feat.trunk(s2)), dim=1)
            bc_probs_first = torch.softmax(state.feat.policy_head(phi_s), dim=1)
        p = state.phi_sa.shape[1]
        t = state.trans
        assert t is not None
        # 2. Expert feature expectation, and the initial states (first kept step per episode).
        mu_e = expert_feature_expectation(
            state.phi_sa.numpy().astype(np.float64), t.episode, t.timestep, cfg.gamma
        )
        first = np.array(
            [
                np.flatnonzero(t.episode == e)[np.argmin(t.timestep[t.episode == e])]
                for e in np.unique(t.episode)
            ]
        )
        s0 = s[torch.as_tensor(first)]

        mus: list[np.ndarray] = []

        # 3. Successor features of a policy, given its action probabilities at s' and s0.
        def successor_features(
            pi_next: Tensor, pi_first: Tensor, j: int
        ) -> Iterator[Stage[DSFNState]]:
            state.td = self._new_td(state, k * p, cfg.sf_hidden, cfg.sf_lr)
            state.td.pi_next = pi_next
            state.td_name = f"sf{j}_td"
            yield Stage(
                f"successor_features_{j}", cfg.sf_steps, self.sf_update, state.data, cfg.sf_batch
            )
            with torch.no_grad():
                mu0 = (pi_first[:, :, None] * state.td.net(s0).view(-1, k, p)).sum(dim=1).mean(0)
            out = mu0.numpy().astype(np.float64)
            if not np.all(np.isfinite(out)):
                raise DivergenceError(f"dsfn: successor features of policy {j} became non-finite")
            mus.append(out)

        def greedy(net: nn.Module, x: Tensor) -> Tensor:
            with torch.no_grad():
                return F.one_hot(net(x).argmax(dim=1), k).float()

        n = s.shape[0]
        if cfg.initial_policy == "uniform":
            pi0_next, pi0_first = torch.full((n, k), 1.0 / k), torch.full((len(first), k), 1.0 / k)
        else:
            pi0_next, pi0_first = bc_probs_next, bc_probs_first[torch.as_tensor(first)]
        yield from successor_features(pi0_next, pi0_first, 0)
        rounds: list[dict[str, Any]] = []
        for j in range(1, cfg.rounds + 1):
            # 4. Max-margin weights against every policy so far.
            w, margin, lam = max_margin_weights(mu_e, np.stack(mus))
            rounds.append({"round": j, "margin": margin, "mixture_weights": lam.tolist()})
            if margin <= cfg.margin_tol and state.nets:
                break  # converged: no direction separates μ_E from the policies so far
            # 5. Batch DQN on the implied reward (1 − γ) wᵀφ(s, a).
            state.td = self._new_td(state, k, cfg.dqn_hidden, cfg.dqn_lr)
            state.td.reward = (1.0 - cfg.gamma) * (
                state.phi_sa @ torch.as_tensor(w, dtype=torch.float32)
            )
            state.td_name = f"dqn{j}_td"
            yield Stage(f"dqn_{j}", cfg.dqn_steps, self.dqn_update, state.data, cfg.dqn_batch)
            net = state.td.net
            state.nets.append(net)
            yield from successor_features(greedy(net, s2), greedy(net, s0), j)

        dists = [float(np.linalg.norm(mu_e - m)) for m in mus]
        chosen = len(state.nets) if cfg.output == "last" else 1 + int(np.argmin(dists[1:]))
        log.info.update(
            {
                "rounds": rounds,
                "feature_distance": dists,
                "chosen_policy": chosen,
                "n_policies": len(state.nets),
            }
        )
        state.chosen = chosen

    def policies(self, state: DSFNState, cfg: DSFNConfig) -> list[MLPPolicy]:
        d, k = state.s.shape[1], state.n_actions
        policy = MLPPolicy(
            d,
            k,
            cfg.dqn_hidden,
            "elu",
            state.mean,
            state.std,
            temperature=cfg.temperature,
            net=state.nets[state.chosen - 1],
        )
        return [policy]
