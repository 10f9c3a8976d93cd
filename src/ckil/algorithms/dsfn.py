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
  policy head instead, as the reference code does (``pi_0 = pi_bc`` in its ``src/run.py``).
  The reference's loop also stops once a policy agrees with 80 % of the expert's actions,
  and it returns a mixture of its policies, π_0 included. Neither is modelled here: the
  mixture is not a Markov policy (see "Output" above), and the benchmark profile's
  ``explain_dsfn_reference`` runs the BC start with ``output="closest"``.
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
  Batched runs (``fit_many``): the R runs' networks are stacked (one batched matmul per
  layer), each run draws its own minibatches, and the max-margin QP between stages is
  solved per run. Each run's loop stops after its own number of rounds: a run that has
  stopped keeps training its slice while others go on, but adds no policy or feature
  expectation, and its log is cut back to the stages it trained for itself, so every run
  equals its fit alone up to float rounding (a single run is bitwise the unbatched code).
* All learning rates 3e-4 (the paper's Appendix G; the design card lists 1e-3 for the
  successor features).
* Observations are standardised with the data's mean and std (``normalize_obs``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ckil.algorithms.base import Learner, RunConfig, obs_stats, option
from ckil.algorithms.engine import Batch, RunData, Runs, StackedMLP, Stage, adam, take_rows
from ckil.data.transitions import Transitions
from ckil.errors import DivergenceError
from ckil.policies import MLPPolicy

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

    ``mu_sa``: (..., B, p); ``phi_sa``: (..., B, p); ``mu_next``: (..., B, K, p) target-network
    successor features at s'; ``pi_next``: (..., B, K) action probabilities at s'; ``done``:
    (..., B) 0/1. Leading axes (runs) are kept: (R, B, ...) inputs give (R,), (B, ...) a scalar.
    """
    boot = (pi_next[..., None] * mu_next).sum(dim=-2)
    target = (1.0 - gamma) * phi_sa + gamma * (1.0 - done)[..., None] * boot
    return ((mu_sa - target.detach()) ** 2).mean(dim=(-2, -1))


def dqn_td_loss(q_sa: Tensor, reward: Tensor, q_next: Tensor, done: Tensor, gamma: float) -> Tensor:
    """mean (Q(s,a) − [r + γ(1−d) max_a' Q̄(s',a')])²; ``q_next`` (..., B, K) from the target
    network, the others (..., B). Leading axes (runs) are kept: (R, B) inputs give (R,)."""
    target = reward + gamma * (1.0 - done) * q_next.max(dim=-1).values
    return ((q_sa - target.detach()) ** 2).mean(dim=-1)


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
    """tanh trunk -> φ(s); policy and next-state heads on φ(s) (built per run, then stacked)."""

    def __init__(self, d: int, k: int) -> None:
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(d, 128), nn.Tanh(), nn.Linear(128, 64), nn.Tanh())
        self.policy_head = nn.Sequential(nn.Linear(64, 128), nn.Tanh(), nn.Linear(128, k))
        self.next_head = nn.Sequential(nn.Linear(64, 128), nn.Tanh(), nn.Linear(128, d))


@dataclass
class _Features:
    """The R runs' feature networks, stacked: φ(s) = tanh(trunk(s)) and the two heads."""

    trunk: StackedMLP
    policy_head: StackedMLP
    next_head: StackedMLP

    def phi(self, x: Tensor) -> Tensor:
        return torch.tanh(self.trunk(x))

    def parameters(self) -> list[Tensor]:
        return [
            *self.trunk.parameters(),
            *self.policy_head.parameters(),
            *self.next_head.parameters(),
        ]


@dataclass
class _TD:
    """The network a TD stage trains, its target copy and optimiser, and the stage's inputs."""

    net: StackedMLP
    target: StackedMLP
    opt: torch.optim.Optimizer
    pi_next: Tensor | None = None  # successor features: π_j(·|s') over the data, (R, N, K)
    reward: Tensor | None = None  # DQN: (1 − γ) wᵀφ(s, a), (R, N)


@dataclass
class DSFNState:
    """Per-run tensors are stacked on a run axis and padded to the largest run (``(R, N,
    ...)``); minibatches index them with each run's own draws (``batch["i"]``)."""

    cfg: DSFNConfig
    runs: Runs
    data: RunData
    means: list[np.ndarray]
    stds: list[np.ndarray]
    s: Tensor
    s2: Tensor
    a: Tensor
    done: Tensor
    feat: _Features
    feat_opt: torch.optim.Optimizer
    n_actions: int
    trans: list[Transitions]
    phi_sa: Tensor = field(default_factory=lambda: torch.zeros(0))
    td: _TD | None = None
    td_name: str = "td"
    nets: list[list[nn.Module]] = field(default_factory=list)  # per run: its DQN policies
    chosen: list[int] = field(default_factory=list)


class DSFN(Learner[DSFNConfig, DSFNState]):
    name = "dsfn"
    Config = DSFNConfig
    batchable = True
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

    def group_key(self, data: Transitions, cfg: DSFNConfig) -> Any:
        n = len(data)
        return (min(cfg.pretrain_batch, n), min(cfg.sf_batch, n), min(cfg.dqn_batch, n))

    def init_state(self, data: Sequence[Transitions], cfg: DSFNConfig, runs: Runs) -> DSFNState:
        d, k = data[0].obs_dim, data[0].n_actions
        means, stds, per_run = [], [], []
        for t in data:
            mean, std = obs_stats(t.states) if cfg.normalize_obs else (np.zeros(d), np.ones(d))
            mean_t = torch.as_tensor(mean, dtype=torch.float32)
            std_t = torch.as_tensor(std, dtype=torch.float32)
            means.append(mean)
            stds.append(std)
            per_run.append(
                {
                    "s": (torch.as_tensor(t.states, dtype=torch.float32) - mean_t) / std_t,
                    "s2": (torch.as_tensor(t.next_states, dtype=torch.float32) - mean_t) / std_t,
                    "a": torch.as_tensor(t.actions, dtype=torch.long),
                    "done": torch.as_tensor(t.terminated, dtype=torch.float32),
                }
            )
        full = RunData.stack(per_run).tensors  # (R, N_max, ...), shorter runs padded
        nets = runs.build(lambda: _FeatureNet(d, k))
        feat = _Features(
            StackedMLP.from_modules([f.trunk for f in nets], "tanh"),
            StackedMLP.from_modules([f.policy_head for f in nets], "tanh"),
            StackedMLP.from_modules([f.next_head for f in nets], "tanh"),
        )
        rows = RunData.stack([{"i": torch.arange(len(t))} for t in data])
        opt = adam(feat.parameters(), lr=cfg.pretrain_lr)
        return DSFNState(
            cfg,
            runs,
            rows,
            means,
            stds,
            full["s"],
            full["s2"],
            full["a"],
            full["done"],
            feat,
            opt,
            k,
            list(data),
            nets=[[] for _ in data],
        )

    def _new_td(self, state: DSFNState, out: int, hidden: tuple[int, ...], lr: float) -> _TD:
        net = StackedMLP.build(state.runs, state.s.shape[2], out, hidden, "elu")
        return _TD(net, net.copy(), adam(net.parameters(), lr=lr))

    # ------------------------------------------------------------------ updates
    def update(self, state: DSFNState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One feature pre-training step: 0.7·CE(a) + 1.0·MSE(s'), per run."""
        assert batch is not None
        c, idx = state.cfg, batch["i"]
        h = state.feat.phi(take_rows(state.s, idx))
        logits, pred = state.feat.policy_head(h), state.feat.next_head(h)
        a, s2 = take_rows(state.a, idx), take_rows(state.s2, idx)
        # per run with torch's mean-reduced cross-entropy: one run is then bitwise the
        # unbatched fit (a batched reduction="none" mean is not)
        ce = torch.stack([F.cross_entropy(logits[r], a[r]) for r in range(len(a))])
        mse = ((pred - s2) ** 2).mean(dim=(1, 2))
        loss = c.ce_weight * ce + c.mse_weight * mse
        state.feat_opt.zero_grad()
        loss.sum().backward()
        state.feat_opt.step()
        return {"pretrain_ce": ce.detach(), "pretrain_mse": mse.detach()}

    def sf_update(self, state: DSFNState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One successor-feature TD step for the current policy, per run."""
        td = state.td
        assert batch is not None and td is not None and td.pi_next is not None
        c, idx, k = state.cfg, batch["i"], state.n_actions
        p = state.phi_sa.shape[2]
        r_, b_ = idx.shape
        a = take_rows(state.a, idx)
        mu_all = td.net(take_rows(state.s, idx)).view(r_, b_, k, p)
        mu_sa = mu_all.gather(2, a[:, :, None, None].expand(r_, b_, 1, p)).squeeze(2)
        with torch.no_grad():
            mu_next = td.target(take_rows(state.s2, idx)).view(r_, b_, k, p)
        phi, pi, done = (take_rows(x, idx) for x in (state.phi_sa, td.pi_next, state.done))
        loss = successor_td_loss(mu_sa, phi, mu_next, pi, done, c.gamma)
        return self._td_step(state, td, loss, step)

    def dqn_update(self, state: DSFNState, batch: Batch | None, step: int) -> dict[str, Tensor]:
        """One batch-DQN step on the implied reward, per run."""
        td = state.td
        assert batch is not None and td is not None and td.reward is not None
        c, idx = state.cfg, batch["i"]
        a = take_rows(state.a, idx)
        q_sa = td.net(take_rows(state.s, idx)).gather(2, a[:, :, None]).squeeze(2)
        with torch.no_grad():
            q_next = td.target(take_rows(state.s2, idx))
        reward, done = take_rows(td.reward, idx), take_rows(state.done, idx)
        loss = dqn_td_loss(q_sa, reward, q_next, done, c.gamma)
        return self._td_step(state, td, loss, step)

    @staticmethod
    def _td_step(state: DSFNState, td: _TD, loss: Tensor, step: int) -> dict[str, Tensor]:
        """The optimiser step of a TD stage and its target sync every ``target_update``."""
        td.opt.zero_grad()
        loss.sum().backward()
        td.opt.step()
        if (step + 1) % state.cfg.target_update == 0:
            td.target.load(td.net)
        return {state.td_name: loss.detach()}

    # ------------------------------------------------------------------- stages
    def stages(self, state: DSFNState, cfg: DSFNConfig) -> Iterator[Stage[DSFNState]]:
        """The loop of the module docstring for R runs at once. Every run takes part in every
        stage; a run whose max-margin loop has stopped (``margin <= margin_tol``) keeps
        training its slice until all have stopped, but adds no policy and no feature
        expectation from then on, and its log is cut back to its own stages at the end."""
        runs, n_runs = state.runs, len(state.runs)
        # 1. Features by BC pre-training.
        yield Stage("features", cfg.pretrain_steps, self.update, state.data, cfg.pretrain_batch)
        k, s, s2, a = state.n_actions, state.s, state.s2, state.a
        with torch.no_grad():
            phi_s = state.feat.phi(s)
            state.phi_sa = torch.cat([phi_s, F.one_hot(a, k).float()], dim=2)
            bc_probs_next = torch.softmax(state.feat.policy_head(state.feat.phi(s2)), dim=2)
            bc_probs_first = torch.softmax(state.feat.policy_head(phi_s), dim=2)
        p = state.phi_sa.shape[2]
        # 2. Expert feature expectation, and the initial states (first kept step per episode).
        mu_e, firsts = [], []
        for r, t in enumerate(state.trans):
            phi_r = state.phi_sa[r, : len(t)].numpy().astype(np.float64)
            mu_e.append(expert_feature_expectation(phi_r, t.episode, t.timestep, cfg.gamma))
            firsts.append(
                torch.as_tensor(
                    [
                        np.flatnonzero(t.episode == e)[np.argmin(t.timestep[t.episode == e])]
                        for e in np.unique(t.episode)
                    ]
                )
            )
        s0 = RunData.stack([{"s0": s[r][f]} for r, f in enumerate(firsts)]).tensors["s0"]
        mus: list[list[np.ndarray]] = [[] for _ in range(n_runs)]
        stopped_at: list[int | None] = [None] * n_runs  # the round a run's loop stopped at

        # 3. Successor features of each run's policy, given its action probabilities at s'
        #    (R, N, K) and at its initial states (per run, (E_r, K)).
        def successor_features(
            pi_next: Tensor, pi_first: list[Tensor], j: int
        ) -> Iterator[Stage[DSFNState]]:
            state.td = self._new_td(state, k * p, cfg.sf_hidden, cfg.sf_lr)
            state.td.pi_next = pi_next
            state.td_name = f"sf{j}_td"
            yield Stage(
                f"successor_features_{j}", cfg.sf_steps, self.sf_update, state.data, cfg.sf_batch
            )
            with torch.no_grad():
                mu_s0 = state.td.net(s0).view(n_runs, -1, k, p)
            for r in range(n_runs):
                if stopped_at[r] is not None:
                    continue
                e = len(firsts[r])
                mu0 = (pi_first[r][:, :, None] * mu_s0[r, :e]).sum(dim=1).mean(0)
                out = mu0.numpy().astype(np.float64)
                if not np.all(np.isfinite(out)):
                    where = f" (run {r}, seed {runs.seeds[r]})" if n_runs > 1 else ""
                    raise DivergenceError(
                        f"dsfn: successor features of policy {j} became non-finite{where}"
                    )
                mus[r].append(out)

        def greedy(x: Tensor) -> Tensor:
            assert state.td is not None
            with torch.no_grad():
                return F.one_hot(state.td.net(x).argmax(dim=2), k).float()

        n = s.shape[1]
        if cfg.initial_policy == "uniform":
            pi0_next = torch.full((n_runs, n, k), 1.0 / k)
            pi0_first = [torch.full((len(f), k), 1.0 / k) for f in firsts]
        else:
            pi0_next = bc_probs_next
            pi0_first = [bc_probs_first[r][f] for r, f in enumerate(firsts)]
        yield from successor_features(pi0_next, pi0_first, 0)
        rounds: list[list[dict[str, Any]]] = [[] for _ in range(n_runs)]
        for j in range(1, cfg.rounds + 1):
            # 4. Max-margin weights of every run against its policies so far.
            weights = []
            for r in range(n_runs):
                w = np.zeros(p)
                if stopped_at[r] is None:
                    w, margin, lam = max_margin_weights(mu_e[r], np.stack(mus[r]))
                    rounds[r].append(
                        {"round": j, "margin": margin, "mixture_weights": lam.tolist()}
                    )
                    if margin <= cfg.margin_tol and state.nets[r]:
                        stopped_at[r] = j  # converged: nothing separates μ_E
                weights.append(torch.as_tensor(w, dtype=torch.float32))
            if all(stop is not None for stop in stopped_at):
                break
            # 5. Batch DQN on each run's implied reward (1 − γ) wᵀφ(s, a).
            state.td = self._new_td(state, k, cfg.dqn_hidden, cfg.dqn_lr)
            state.td.reward = (1.0 - cfg.gamma) * torch.stack(
                [state.phi_sa[r] @ w for r, w in enumerate(weights)]
            )
            state.td_name = f"dqn{j}_td"
            yield Stage(f"dqn_{j}", cfg.dqn_steps, self.dqn_update, state.data, cfg.dqn_batch)
            for r in range(n_runs):
                if stopped_at[r] is None:
                    state.nets[r].append(state.td.net.module(r))
            g0 = greedy(s0)
            yield from successor_features(
                greedy(s2), [g0[r, : len(f)] for r, f in enumerate(firsts)], j
            )

        state.chosen = []
        for r, log in enumerate(runs.logs):
            dists = [float(np.linalg.norm(mu_e[r] - m)) for m in mus[r]]
            n_pol = len(state.nets[r])
            chosen = n_pol if cfg.output == "last" else 1 + int(np.argmin(dists[1:]))
            log.info.update(
                {
                    "rounds": rounds[r],
                    "feature_distance": dists,
                    "chosen_policy": chosen,
                    "n_policies": n_pol,
                }
            )
            stop = stopped_at[r]
            if stop is not None:  # drop the terms of the stages trained after it stopped
                later = {
                    f"{kind}{i}_td" for i in range(stop, cfg.rounds + 1) for kind in ("dqn", "sf")
                }
                log.records = [rec for rec in log.records if not later & rec.keys()]
            state.chosen.append(chosen)

    def policies(self, state: DSFNState, cfg: DSFNConfig) -> list[MLPPolicy]:
        d, k = state.s.shape[2], state.n_actions
        return [
            MLPPolicy(
                d,
                k,
                cfg.dqn_hidden,
                "elu",
                state.means[r],
                state.stds[r],
                temperature=cfg.temperature,
                net=state.nets[r][state.chosen[r] - 1],
            )
            for r in range(len(state.nets))
        ]
