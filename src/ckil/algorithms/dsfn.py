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
  rounds: about 900,000 updates, 15 to 30 minutes on one CPU core. The default budget is
  5,000 pre-training steps, 2,000 successor-feature steps per policy and 3,000 DQN steps
  per round for up to 5 rounds (about 32,000 updates, roughly a minute on one shared core).
* All learning rates 3e-4 (the paper's Appendix G; the design card lists 1e-3 for the
  successor features).
* Observations are standardised with the data's mean and std (``normalize_obs``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ckil.algorithms.base import Learner, TrainingLog, batch_indices, obs_stats, option, train_loop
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
class DSFNConfig:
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
    seed: int = option(0, "seed for initialisation and minibatch sampling", low=0)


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
    mu_sa: Any, phi_sa: Any, mu_next: Any, pi_next: Any, done: Any, gamma: float
) -> Any:
    """mean ‖μ(s,a) − [(1−γ)φ(s,a) + γ(1−d) Σ_a' π(a'|s') μ̄(s',a')]‖² / p.

    ``mu_sa``: (B, p); ``phi_sa``: (B, p); ``mu_next``: (B, K, p) target-network successor
    features at s'; ``pi_next``: (B, K) action probabilities at s'; ``done``: (B,) 0/1.
    """
    boot = (pi_next[:, :, None] * mu_next).sum(dim=1)
    target = (1.0 - gamma) * phi_sa + gamma * (1.0 - done)[:, None] * boot
    return ((mu_sa - target.detach()) ** 2).mean()


def dqn_td_loss(q_sa: Any, reward: Any, q_next: Any, done: Any, gamma: float) -> Any:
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
class _FeatureNet:
    """tanh trunk -> φ(s); policy and next-state heads on φ(s)."""

    def __init__(self, d: int, k: int) -> None:
        from torch import nn

        self.trunk = nn.Sequential(nn.Linear(d, 128), nn.Tanh(), nn.Linear(128, 64), nn.Tanh())
        self.policy_head = nn.Sequential(nn.Linear(64, 128), nn.Tanh(), nn.Linear(128, k))
        self.next_head = nn.Sequential(nn.Linear(64, 128), nn.Tanh(), nn.Linear(128, d))

    def parameters(self) -> list[Any]:
        return [
            *self.trunk.parameters(),
            *self.policy_head.parameters(),
            *self.next_head.parameters(),
        ]


class DSFN(Learner):
    name = "dsfn"
    Config = DSFNConfig
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "paper": {
            "rounds": 10,
            "pretrain_steps": 50_000,
            "sf_steps": 50_000,
            "dqn_steps": 30_000,
        }
    }

    def _fit(
        self, data: Transitions, rng: np.random.Generator, progress: bool
    ) -> tuple[Any, TrainingLog]:
        import torch
        import torch.nn.functional as F

        c: DSFNConfig = self.config
        d, k, n = data.obs_dim, data.n_actions, len(data)
        mean, std = obs_stats(data.states) if c.normalize_obs else (np.zeros(d), np.ones(d))
        mean_t = torch.as_tensor(mean, dtype=torch.float32)
        std_t = torch.as_tensor(std, dtype=torch.float32)
        s = (torch.as_tensor(data.states, dtype=torch.float32) - mean_t) / std_t
        s2 = (torch.as_tensor(data.next_states, dtype=torch.float32) - mean_t) / std_t
        a = torch.as_tensor(data.actions, dtype=torch.long)
        done = torch.as_tensor(data.terminated, dtype=torch.float32)
        log = TrainingLog()

        # 1. Features by BC pre-training.
        feat = _FeatureNet(d, k)
        opt = torch.optim.Adam(feat.parameters(), lr=c.pretrain_lr)

        def pretrain_step(t: int) -> dict[str, float]:
            idx = torch.as_tensor(batch_indices(rng, n, c.pretrain_batch))
            h = feat.trunk(s[idx])
            ce = F.cross_entropy(feat.policy_head(h), a[idx])
            mse = F.mse_loss(feat.next_head(h), s2[idx])
            loss = c.ce_weight * ce + c.mse_weight * mse
            opt.zero_grad()
            loss.backward()
            opt.step()
            return {"pretrain_ce": ce.item(), "pretrain_mse": mse.item()}

        train_loop(
            self.name,
            c.pretrain_steps,
            pretrain_step,
            log_every=c.log_every,
            progress=progress,
            log=log,
            desc="dsfn features",
        )
        with torch.no_grad():
            phi_s = feat.trunk(s)
            phi_sa = torch.cat([phi_s, F.one_hot(a, k).float()], dim=1)
            bc_probs_next = torch.softmax(feat.policy_head(feat.trunk(s2)), dim=1)
            bc_probs_first = torch.softmax(feat.policy_head(phi_s), dim=1)
        p = phi_sa.shape[1]

        # 2. Expert feature expectation, and the initial states (first kept step per episode).
        mu_e = expert_feature_expectation(
            phi_sa.numpy().astype(np.float64), data.episode, data.timestep, c.gamma
        )
        first = np.array(
            [
                np.flatnonzero(data.episode == e)[np.argmin(data.timestep[data.episode == e])]
                for e in np.unique(data.episode)
            ]
        )
        s0 = s[torch.as_tensor(first)]

        # 3. Successor features of a policy, given its action probabilities at s' and s0.
        def successor_features(pi_next: Any, pi_first: Any, j: int) -> np.ndarray:
            net = build_mlp(d, k * p, c.sf_hidden, "elu")
            target = copy.deepcopy(net)
            sf_opt = torch.optim.Adam(net.parameters(), lr=c.sf_lr)

            def sf_step(t: int) -> dict[str, float]:
                idx = torch.as_tensor(batch_indices(rng, n, c.sf_batch))
                mu_sa = net(s[idx]).view(-1, k, p)[torch.arange(idx.shape[0]), a[idx]]
                with torch.no_grad():
                    mu_next = target(s2[idx]).view(-1, k, p)
                loss = successor_td_loss(
                    mu_sa, phi_sa[idx], mu_next, pi_next[idx], done[idx], c.gamma
                )
                sf_opt.zero_grad()
                loss.backward()
                sf_opt.step()
                if (t + 1) % c.target_update == 0:
                    target.load_state_dict(net.state_dict())
                return {f"sf{j}_td": loss.item()}

            train_loop(
                self.name,
                c.sf_steps,
                sf_step,
                log_every=c.log_every,
                progress=progress,
                log=log,
                desc=f"dsfn successor features {j}",
            )
            with torch.no_grad():
                mu0 = (pi_first[:, :, None] * net(s0).view(-1, k, p)).sum(dim=1).mean(dim=0)
            out = mu0.numpy().astype(np.float64)
            if not np.all(np.isfinite(out)):
                raise DivergenceError(f"dsfn: successor features of policy {j} became non-finite")
            return out

        # 5. Batch DQN on the implied reward (1 − γ) wᵀφ(s, a).
        def dqn(w: np.ndarray, j: int) -> Any:
            net = build_mlp(d, k, c.dqn_hidden, "elu")
            target = copy.deepcopy(net)
            q_opt = torch.optim.Adam(net.parameters(), lr=c.dqn_lr)
            reward = (1.0 - c.gamma) * (phi_sa @ torch.as_tensor(w, dtype=torch.float32))

            def dqn_step(t: int) -> dict[str, float]:
                idx = torch.as_tensor(batch_indices(rng, n, c.dqn_batch))
                q_sa = net(s[idx]).gather(1, a[idx, None]).squeeze(1)
                with torch.no_grad():
                    q_next = target(s2[idx])
                loss = dqn_td_loss(q_sa, reward[idx], q_next, done[idx], c.gamma)
                q_opt.zero_grad()
                loss.backward()
                q_opt.step()
                if (t + 1) % c.target_update == 0:
                    target.load_state_dict(net.state_dict())
                return {f"dqn{j}_td": loss.item()}

            train_loop(
                self.name,
                c.dqn_steps,
                dqn_step,
                log_every=c.log_every,
                progress=progress,
                log=log,
                desc=f"dsfn dqn {j}",
            )
            return net

        def greedy(net: Any, x: Any) -> Any:
            with torch.no_grad():
                return F.one_hot(net(x).argmax(dim=1), k).float()

        if c.initial_policy == "uniform":
            pi0_next, pi0_first = torch.full((n, k), 1.0 / k), torch.full((len(first), k), 1.0 / k)
        else:
            pi0_next, pi0_first = bc_probs_next, bc_probs_first[torch.as_tensor(first)]
        mus = [successor_features(pi0_next, pi0_first, 0)]
        nets: list[Any] = []
        rounds: list[dict[str, Any]] = []
        for j in range(1, c.rounds + 1):
            # 4. Max-margin weights against every policy so far.
            w, margin, lam = max_margin_weights(mu_e, np.stack(mus))
            rounds.append({"round": j, "margin": margin, "mixture_weights": lam.tolist()})
            if margin <= c.margin_tol and nets:
                break  # converged: no direction separates μ_E from the policies so far
            net = dqn(w, j)
            nets.append(net)
            mus.append(successor_features(greedy(net, s2), greedy(net, s0), j))

        dists = [float(np.linalg.norm(mu_e - m)) for m in mus]
        chosen = len(nets) if c.output == "last" else 1 + int(np.argmin(dists[1:]))
        log.info.update(
            {
                "rounds": rounds,
                "feature_distance": dists,
                "chosen_policy": chosen,
                "n_policies": len(nets),
            }
        )
        policy = MLPPolicy(
            d,
            k,
            c.dqn_hidden,
            "elu",
            mean,
            std,
            temperature=c.temperature,
            net=nets[chosen - 1],
        )
        return policy, log
