"""Resolve an expert by name and collect demonstrations from it.

Expert names
------------
``zoo``
    The shipped expert of the paper's setup (:mod:`ckil.experts.zoo`): a trained DQN / A2C /
    PPO network for CartPole-v1 / Acrobot-v1 / LunarLander-v3 and, for MountainCar-v0, the
    heuristic perturbed with epsilon = 0.05 -- ``collect`` applies that epsilon when its
    ``epsilon`` argument is left at ``None`` (see :func:`ckil.experts.zoo.zoo_epsilon`).
``heuristic``
    The built-in rule for the environment (:mod:`ckil.experts.heuristics`).
``sb3:[algo:]PATH``
    A Stable-Baselines3 model file (needs the ``[sb3]`` extra).
``random``
    Uniformly random actions (useful as a reference, not as an expert).
``policy:PATH``
    A policy saved by ckil (``.safetensors``).
"""

from __future__ import annotations

from ckil.data.episodes import Dataset, Episode
from ckil.envs.registry import resolve_env_id, space_info
from ckil.errors import CkilError
from ckil.policies import Policy

__all__ = ["collect", "get_expert"]


def get_expert(name: str, env_id: str) -> Policy:
    """The expert ``name`` for ``env_id`` as a :class:`~ckil.policies.Policy`."""
    from ckil.experts.heuristics import HEURISTICS, HeuristicExpert

    env_id = resolve_env_id(env_id)
    if name == "zoo":
        from ckil.experts.zoo import load_zoo_expert

        return load_zoo_expert(env_id)
    if name == "heuristic":
        if env_id not in HEURISTICS:
            raise CkilError(
                f"no built-in heuristic expert for {env_id}; known: {', '.join(HEURISTICS)}"
            )
        return HeuristicExpert(env_id)
    if name == "random":
        from ckil.policies import RandomPolicy

        return RandomPolicy(space_info(env_id)[1])
    if name.startswith("sb3:"):
        from ckil.experts.sb3 import load_sb3_expert

        return load_sb3_expert(name, env_id)
    if name.startswith("policy:"):
        from ckil.policies import load_policy

        return load_policy(name.split(":", 1)[1])
    raise CkilError(f"unknown expert {name!r}; use zoo, heuristic, random, sb3:PATH or policy:PATH")


def collect(
    env_id: str,
    expert: str | Policy = "heuristic",
    n_episodes: int = 10,
    seed: int = 0,
    *,
    epsilon: float | None = None,
    deterministic: bool = True,
    n_envs: int = 16,
    progress: bool = False,
) -> Dataset:
    """Roll out ``expert`` for ``n_episodes`` (episode i resets with seed ``seed + i``).

    ``epsilon`` replaces each action by a uniformly random one with that probability (the
    paper's MountainCar data uses 0.05). ``None`` (the default) means the expert's own
    perturbation: 0.05 for ``expert="zoo"`` on MountainCar-v0, 0 otherwise. The same
    arguments always give the same dataset.
    """
    from ckil.evaluation import rollout
    from ckil.experts.zoo import zoo_epsilon

    env_id = resolve_env_id(env_id)
    if epsilon is None:
        epsilon = zoo_epsilon(env_id) if expert == "zoo" else 0.0
    name = expert if isinstance(expert, str) else type(expert).__name__
    pol = get_expert(expert, env_id) if isinstance(expert, str) else expert
    _, _, traces = rollout(
        env_id,
        pol,
        n_episodes,
        seed,
        n_envs=n_envs,
        deterministic=deterministic,
        epsilon=epsilon,
        record=True,
        progress=progress,
        desc=f"collect {env_id}",
    )
    assert traces is not None
    episodes = tuple(
        Episode(t["observations"], t["actions"], t["rewards"], t["terminated"], t["truncated"])
        for t in traces
    )
    _, n_actions = space_info(env_id)
    meta = {
        "expert": name,
        "seed": int(seed),
        "epsilon": float(epsilon),
        "deterministic": bool(deterministic),
    }
    return Dataset(episodes, n_actions, -1, env_id, meta)
