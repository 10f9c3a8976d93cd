"""The shipped ("zoo") experts: the paper's demonstrators, trained and shipped by ckil.

The paper's demonstrations come from RL-Baselines3-Zoo agents (DQN for CartPole-v1, A2C for
Acrobot-v1, PPO for LunarLander) and, for MountainCar-v0, from a hand-written policy whose
actions are replaced by uniformly random ones with probability 0.05. Hub weights cannot be
downloaded at run time, so ckil trained its own agents with the zoo's tuned
hyperparameters (``ckil experts train ENV``, :mod:`ckil.experts.zoo_train`) and ships them
in ``ckil/experts/zoo/``:

``ENV.safetensors``
    the agent's network as a ckil :class:`~ckil.policies.MLPPolicy` (plain weights and a
    JSON header; loading needs neither SB3, nor pickle, nor a network). It reads raw
    environment observations: VecNormalize statistics, where the zoo uses them (A2C on
    Acrobot), are built in as ``obs_mean`` / ``obs_std`` / ``obs_clip``.
``ENV.json``
    the card: environment, algorithm, hyperparameters, training steps, seed and the mean
    and std return and mean length over 300 evaluation episodes (seeds 10,000-10,299).

``get_expert("zoo", env_id)`` returns the shipped expert. MountainCar-v0 has no trained
network: its zoo expert is the built-in heuristic, and its perturbation is applied by the
collector -- :func:`zoo_epsilon` gives 0.05 for it (0 elsewhere), and
:func:`ckil.experts.collect` and ``ckil collect`` use that value when ``epsilon`` is not
given. Experts act deterministically (argmax) by default; ``deterministic=False`` samples
from the policy's probabilities (for DQN these are ``softmax(Q)``).
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

from ckil.envs.registry import resolve_env_id
from ckil.errors import CkilError
from ckil.policies import Policy

__all__ = [
    "ZOO_ENVS",
    "ZOO_EPSILON",
    "load_zoo_expert",
    "zoo_card",
    "zoo_cards",
    "zoo_epsilon",
    "zoo_file",
]

ZOO_ENVS = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3", "MountainCar-v0")
# Experts whose demonstrations are epsilon-perturbed by the collector (the paper's MountainCar).
ZOO_EPSILON = {"MountainCar-v0": 0.05}
# Environments whose zoo expert is a built-in heuristic rather than a shipped network.
HEURISTIC_ZOO_ENVS = ("MountainCar-v0",)


def _check(env_id: str) -> str:
    env_id = resolve_env_id(env_id)
    if env_id not in ZOO_ENVS:
        raise CkilError(f"no zoo expert for {env_id}; zoo experts: {', '.join(ZOO_ENVS)}")
    return env_id


def zoo_file(env_id: str, suffix: str = ".safetensors") -> Any:
    """The packaged file ``zoo/ENV<suffix>`` (an importlib Traversable)."""
    return resources.files("ckil.experts").joinpath(f"zoo/{_check(env_id)}{suffix}")


def zoo_epsilon(env_id: str) -> float:
    """The perturbation the collector applies to the zoo expert of ``env_id``."""
    return float(ZOO_EPSILON.get(resolve_env_id(env_id), 0.0))


def zoo_card(env_id: str) -> dict[str, Any]:
    """The JSON card shipped next to the zoo expert of ``env_id``."""
    f = zoo_file(env_id, ".json")
    if not f.is_file():
        raise CkilError(f"the zoo expert card for {env_id} is missing from the package")
    return dict(json.loads(f.read_text()))


def zoo_cards() -> dict[str, dict[str, Any]]:
    """Every shipped card, by environment id."""
    return {e: zoo_card(e) for e in ZOO_ENVS if zoo_file(e, ".json").is_file()}


def load_zoo_expert(env_id: str) -> Policy:
    """The shipped expert of ``env_id`` as a :class:`~ckil.policies.Policy` (no network,
    no SB3, no pickle). MountainCar-v0 gives the heuristic; see :func:`zoo_epsilon`."""
    env_id = _check(env_id)
    if env_id in HEURISTIC_ZOO_ENVS:
        from ckil.experts.heuristics import HeuristicExpert

        return HeuristicExpert(env_id)
    from ckil.policies import load_policy

    f = zoo_file(env_id)
    if not f.is_file():
        raise CkilError(f"the zoo expert for {env_id} is missing from the package")
    with resources.as_file(f) as path:
        return load_policy(path)


def measure_zoo_expert(
    env_id: str,
    n_episodes: int = 300,
    seed: int = 10_000,
    *,
    n_envs: int = 16,
    progress: bool = False,
) -> dict[str, Any]:
    """Mean and std return and mean length of the zoo expert as the collector runs it
    (deterministic actions, with its :func:`zoo_epsilon` perturbation), episode ``i``
    seeded ``seed + i``: the numbers a card records."""
    import numpy as np

    from ckil.evaluation import rollout

    env_id = _check(env_id)
    eps = zoo_epsilon(env_id)
    returns, lengths, _ = rollout(
        env_id,
        load_zoo_expert(env_id),
        n_episodes,
        seed,
        n_envs=n_envs,
        epsilon=eps,
        progress=progress,
        desc=f"measure {env_id}",
    )
    return {
        "episodes": int(n_episodes),
        "seeds": f"{seed}..{seed + n_episodes - 1}",
        "deterministic": True,
        "epsilon": eps,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "mean_length": float(np.mean(lengths)),
    }


def heuristic_card(env_id: str, n_episodes: int = 300, progress: bool = False) -> dict[str, Any]:
    """The card of a heuristic zoo expert (MountainCar-v0), measured now."""
    import ckil

    env_id = _check(env_id)
    if env_id not in HEURISTIC_ZOO_ENVS:
        raise CkilError(f"the zoo expert of {env_id} is a trained network, not a heuristic")
    return {
        "env_id": env_id,
        "expert": "zoo",
        "algorithm": "heuristic",
        "source": (
            "ckil.experts.heuristics (push in the direction of the velocity), actions replaced "
            "by uniformly random ones with probability epsilon by the collector, as in the paper"
        ),
        "epsilon": zoo_epsilon(env_id),
        "hyperparameters": {},
        "training_steps": 0,
        "seed": None,
        "evaluation": measure_zoo_expert(env_id, n_episodes, progress=progress),
        "versions": {"ckil": ckil.__version__},
    }
