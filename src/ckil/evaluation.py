"""Vectorised rollouts, evaluation metrics and reference returns.

Episode ``i`` of a rollout with base seed ``seed`` always resets its environment with seed
``seed + i`` and, for stochastic action choice or epsilon-perturbation, draws from its own
generator ``np.random.default_rng([seed, i])``. Results therefore do not depend on the number
of parallel environments: ``n_envs`` changes speed, never numbers.

Rollouts step ``n_envs`` Gymnasium environments side by side, as Gymnasium's
``SyncVectorEnv`` does, with one batched policy call per step for all live environments. A
finished slot is reset at once with the next episode's seed. Deviation from ``SyncVectorEnv``:
ckil steps only the *live* slots. ``SyncVectorEnv`` steps every slot on every call, so near
the end of a rollout, when fewer episodes remain than slots, it would keep simulating (and
resetting) idle environments whose results are thrown away; with LunarLander's variable
episode lengths that waste was about a third of all physics steps. Stepping the environments
directly also skips the vector env's per-step info merging.
"""

from __future__ import annotations

import itertools
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ckil.envs.compat import check_compatible
from ckil.envs.registry import make_env, resolve_env_id
from ckil.errors import CkilError
from ckil.policies import Policy

__all__ = [
    "KL_FLOOR",
    "EvalResult",
    "empirical_kl",
    "evaluate",
    "evaluate_sequential",
    "held_out_states",
    "random_return",
    "rollout",
]


@dataclass(frozen=True)
class EvalResult:
    """Returns of ``n_episodes`` evaluation episodes (episode ``i`` used seed ``seed + i``)."""

    env_id: str
    variant: str
    seed: int
    returns: np.ndarray
    lengths: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def n_episodes(self) -> int:
        return int(self.returns.shape[0])

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["returns"] = [float(r) for r in self.returns]
        d["lengths"] = [int(x) for x in self.lengths]
        d["mean"] = self.mean
        d["std"] = self.std
        d["n_episodes"] = self.n_episodes
        return d


def _choose(
    policy: Policy,
    obs: np.ndarray,
    slots: np.ndarray,
    rngs: list[np.random.Generator | None],
    deterministic: bool,
    epsilon: float,
    n_actions: int,
) -> np.ndarray:
    from ckil.policies import sample_actions

    x = obs[slots]
    if deterministic:
        acts = np.asarray(policy.predict(x, deterministic=True), dtype=np.int64).reshape(-1)
    else:
        probs = np.asarray(policy.action_probabilities(x), dtype=np.float64)
        acts = np.empty(len(slots), np.int64)
        for j, k in enumerate(slots):
            acts[j] = sample_actions(probs[j : j + 1], rngs[k])[0]
    if epsilon > 0:
        for j, k in enumerate(slots):
            rng = rngs[k]
            assert rng is not None
            if rng.random() < epsilon:
                acts[j] = rng.integers(n_actions)
    return acts


def rollout(
    env_id: str,
    policy: Policy,
    n_episodes: int,
    seed: int = 0,
    *,
    n_envs: int = 16,
    deterministic: bool = True,
    epsilon: float = 0.0,
    variant: str = "normal",
    record: bool = False,
    progress: bool = False,
    desc: str = "rollout",
    n_workers: int = 1,
    episode_offset: int = 0,
) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]] | None]:
    """Run ``n_episodes`` episodes of ``policy``; return (returns, lengths, recorded episodes).

    With ``record=True`` each episode is also returned as a dict of arrays ``observations``
    (T+1, d), ``actions`` (T,), ``rewards`` (T,) and the ``terminated``/``truncated`` flags.
    ``n_workers > 1`` splits the episodes into contiguous blocks run by that many forked
    worker processes (each with one torch thread); episode i still uses seed ``seed + i``, so
    the numbers do not change. ``episode_offset`` numbers this call's episodes from there
    (used by the workers).
    """
    if int(n_workers) < 1:
        raise CkilError(f"n_workers must be >= 1, got {n_workers}")
    if int(seed) < 0:
        raise CkilError(f"seed must be >= 0, got {seed}")
    if int(n_workers) > 1 and n_episodes > 1:
        return _rollout_parallel(
            env_id,
            policy,
            n_episodes,
            seed,
            int(n_workers),
            n_envs=n_envs,
            deterministic=deterministic,
            epsilon=epsilon,
            variant=variant,
            record=record,
            progress=progress,
            desc=desc,
        )

    from ckil.progress import progress_bar

    if n_episodes < 1:
        raise CkilError(f"n_episodes must be >= 1, got {n_episodes}")
    if int(n_envs) < 1:
        raise CkilError(f"n_envs must be >= 1, got {n_envs}")
    if not 0.0 <= epsilon <= 1.0:
        raise CkilError(f"epsilon must be in [0, 1], got {epsilon}")
    env_id = resolve_env_id(env_id)
    k = min(int(n_envs), n_episodes)
    envs = [make_env(env_id, variant)]
    try:
        check_compatible(policy, envs[0])
        n_actions = int(envs[0].action_space.n)
        envs += [make_env(env_id, variant) for _ in range(k - 1)]
        need_rng = (not deterministic) or epsilon > 0
        returns = np.zeros(n_episodes)
        lengths = np.zeros(n_episodes, np.int64)
        traces: list[dict[str, Any]] | None = [None] * n_episodes if record else None  # type: ignore[list-item]
        episode_of = np.full(k, -1, np.int64)  # which episode each slot is running (-1: idle)
        rngs: list[np.random.Generator | None] = [None] * k
        buf: list[dict[str, list[Any]]] = [dict(o=[], a=[], r=[]) for _ in range(k)]
        obs: np.ndarray | None = None
        next_ep = 0

        def start(s: int) -> None:
            # Slot s starts the next episode, reset with its own seed.
            nonlocal next_ep, obs
            e = next_ep
            next_ep += 1
            o, _ = envs[s].reset(seed=seed + episode_offset + e)
            o = np.asarray(o, dtype=np.float64).reshape(-1)
            if obs is None:
                obs = np.zeros((k, o.shape[0]))
            obs[s] = o
            episode_of[s] = e
            rngs[s] = np.random.default_rng([seed, episode_offset + e]) if need_rng else None
            if record:
                buf[s] = dict(o=[o.copy()], a=[], r=[])

        for s in range(k):
            start(s)
        assert obs is not None
        done_count = 0
        bar = progress_bar(total=n_episodes, desc=desc, disable=not progress, unit="ep")
        live = np.arange(k)
        while done_count < n_episodes:
            acts = _choose(policy, obs, live, rngs, deterministic, epsilon, n_actions)
            ended = False
            for j, s in enumerate(live.tolist()):
                a = acts[j]  # np.int64: Gymnasium's Discrete.contains checks it faster than int
                o2, r, term, trunc, _ = envs[s].step(a)
                e = int(episode_of[s])
                returns[e] += float(r)
                lengths[e] += 1
                obs[s] = np.asarray(o2, dtype=np.float64).reshape(-1)
                if record:
                    buf[s]["a"].append(int(a))
                    buf[s]["r"].append(float(r))
                    buf[s]["o"].append(obs[s].copy())
                if term or trunc:
                    if record and traces is not None:
                        traces[e] = {
                            "observations": np.array(buf[s]["o"]),
                            "actions": np.array(buf[s]["a"], np.int64),
                            "rewards": np.array(buf[s]["r"]),
                            "terminated": bool(term),
                            "truncated": bool(trunc) and not bool(term),
                        }
                    done_count += 1
                    bar.update(1)
                    ended = True
                    if next_ep < n_episodes:
                        start(s)
                    else:
                        episode_of[s] = -1  # no episode left: the slot stays idle
            if ended:
                live = np.flatnonzero(episode_of >= 0)
        bar.close()
    finally:
        for env in envs:
            env.close()
    return returns, lengths, traces


# The policy reaches forked workers by inheritance, not pickling, so any policy works.
_FORK_POLICY: Any = None


def _init_rollout_worker() -> None:
    from ckil.workers import exit_with_parent

    exit_with_parent()  # no orphans: the worker ends within seconds when its parent dies


def _rollout_worker(
    args: tuple[Any, ...],
) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]] | None]:
    # One torch thread per worker. A forked worker shares the parent's modules: a policy that
    # uses torch has loaded it there, and importing torch only to pin its threads would cost
    # every worker seconds (measured ~10 s each under load) for a policy that never calls it.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
    env_id, count, seed, offset, kwargs = args
    return rollout(env_id, _FORK_POLICY, count, seed, episode_offset=offset, **kwargs)


def _rollout_parallel(
    env_id: str,
    policy: Policy,
    n_episodes: int,
    seed: int,
    n_workers: int,
    *,
    progress: bool,
    desc: str,
    **kwargs: Any,
) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]] | None]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from ckil.progress import progress_bar

    w = min(n_workers, n_episodes)
    bounds = np.linspace(0, n_episodes, w + 1).astype(int)
    tasks = [(env_id, int(b - a), seed, int(a), kwargs) for a, b in itertools.pairwise(bounds)]
    global _FORK_POLICY
    _FORK_POLICY = policy
    bar = progress_bar(total=n_episodes, desc=desc, disable=not progress, unit="ep")
    with ProcessPoolExecutor(
        w, mp_context=mp.get_context("fork"), initializer=_init_rollout_worker
    ) as pool:
        parts = []
        for part in pool.map(_rollout_worker, tasks):
            parts.append(part)
            bar.update(len(part[0]))
    bar.close()
    traces = None
    if kwargs.get("record"):
        traces = [t for p in parts for t in (p[2] or [])]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]), traces


def evaluate(
    policy: Policy,
    env_id: str,
    n_episodes: int = 300,
    seed: int = 10_000,
    *,
    n_envs: int = 16,
    deterministic: bool = True,
    variant: str = "normal",
    progress: bool = False,
    n_workers: int = 1,
) -> EvalResult:
    """Mean, std and per-episode returns of ``policy`` over ``n_episodes`` seeded episodes.

    The default base seed 10,000 keeps evaluation episodes apart from the collection seeds
    ckil uses by default (0, 1, ...). ``n_workers`` forks that many processes, each running
    ``n_envs`` environments on a block of the episodes (same numbers, more cores).
    """
    env_id = resolve_env_id(env_id)
    r, ln, _ = rollout(
        env_id,
        policy,
        n_episodes,
        seed,
        n_envs=n_envs,
        deterministic=deterministic,
        variant=variant,
        progress=progress,
        desc=f"evaluate {env_id}",
        n_workers=n_workers,
    )
    return EvalResult(env_id, variant, int(seed), r, ln)


def evaluate_sequential(
    policy: Policy, env_id: str, n_episodes: int, seed: int = 10_000, variant: str = "normal"
) -> EvalResult:
    """One episode at a time, one policy call per step: the slow reference path.

    It produces the same returns as :func:`evaluate` for a deterministic policy; it exists
    for the throughput benchmark and as an independent check in the tests.
    """
    env_id = resolve_env_id(env_id)
    env = make_env(env_id, variant)
    returns, lengths = np.zeros(n_episodes), np.zeros(n_episodes, np.int64)
    try:
        for i in range(n_episodes):
            obs, _ = env.reset(seed=seed + i)
            done = False
            while not done:
                x = np.asarray(obs, np.float64).reshape(1, -1)
                a = np.int64(policy.predict(x, deterministic=True)[0])
                obs, r, term, trunc, _ = env.step(a)
                returns[i] += float(r)
                lengths[i] += 1
                done = bool(term or trunc)
    finally:
        env.close()
    return EvalResult(env_id, variant, int(seed), returns, lengths)


def random_return(
    env_id: str, n_episodes: int = 100, seed: int = 10_000, variant: str = "normal"
) -> EvalResult:
    """Reference level of a uniformly random policy (seeded per episode)."""
    from ckil.envs.registry import space_info
    from ckil.policies import RandomPolicy

    _, n_actions = space_info(env_id)
    env_id = resolve_env_id(env_id)
    r, ln, _ = rollout(
        env_id, RandomPolicy(n_actions), n_episodes, seed, deterministic=False, variant=variant
    )
    return EvalResult(env_id, variant, int(seed), r, ln)


KL_FLOOR = 1e-3


def empirical_kl(
    expert: Policy, policy: Policy, states: np.ndarray, floor: float = KL_FLOOR
) -> float:
    """Mean over ``states`` of KL(expert(. | s) || policy(. | s)), in nats: the one KL of ckil.

    The paper's Appendix C metric. ``states`` should be states the expert visits that the
    learner did *not* train on (:func:`held_out_states`); on the training states the number
    is in-sample.

    The floor: the learner's probabilities are clipped below at ``floor`` and renormalised
    (so they stay a distribution) before the log; a policy whose probabilities are all at
    least ``floor`` is scored exactly. A learner that rules out an action the expert takes
    with probability p then pays about ``p ln(p / floor)`` nats for it instead of an
    unbounded amount. With the default ``floor = 1e-3`` and MountainCar's epsilon = 0.05
    expert (p = 1/60 per non-greedy action) that is 0.047 nats per ruled-out action, against
    0.39 nats with a 1e-12 clip: the metric then measures where the learner puts its mass,
    not how far below 1e-3 it pushed an unlikely action. ``floor = 0`` gives the raw KL
    (infinite where q = 0 < p)."""
    if not 0.0 <= floor < 0.5:
        raise ValueError(f"KL floor must be in [0, 0.5), got {floor}")
    p = np.asarray(expert.action_probabilities(states), np.float64)
    q = np.asarray(policy.action_probabilities(states), np.float64)
    if p.shape != q.shape:
        raise ValueError(f"expert and policy probabilities differ in shape: {p.shape} vs {q.shape}")
    if floor > 0:
        q = np.maximum(q, floor)
        q = q / q.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * (np.log(p) - np.log(q)), 0.0)
    return float(terms.sum(axis=1).mean())


def held_out_states(
    pool: Any, exclude: Sequence[int], n_episodes: int = 100, seed: int = 0
) -> np.ndarray:
    """Observations of up to ``n_episodes`` episodes of ``pool`` (a Dataset) that are not in
    ``exclude`` (the training draw), drawn with ``default_rng(seed)``, every observation of
    each (the states the expert visits, counted with multiplicity).

    Raises ``ValueError`` when every episode of the pool is excluded."""
    excluded = set(int(i) for i in exclude)
    free = np.array([i for i in range(len(pool.episodes)) if i not in excluded], dtype=np.int64)
    if free.size == 0:
        raise ValueError("no held-out episode: every episode of the pool was used for training")
    pick = np.random.default_rng(seed).permutation(free)[: max(1, n_episodes)]
    return np.concatenate([pool.episodes[int(i)].observations for i in np.sort(pick)])
