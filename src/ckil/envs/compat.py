"""The one compatibility check between a dataset or policy and an environment."""

from __future__ import annotations

from typing import Any

import numpy as np

from ckil.errors import CkilError

__all__ = ["check_compatible"]


def check_compatible(
    obj: Any, env: Any, *, what: str | None = None, error: type[CkilError] = CkilError
) -> None:
    """Raise ``error`` (one line) unless ``obj``'s spaces match ``env``'s.

    ``obj`` is anything with ``n_actions`` and, optionally, ``obs_dim`` (a
    :class:`~ckil.data.Dataset`, a policy); an ``obs_dim`` of ``None`` is not checked.
    ``env`` is a Gymnasium environment (single or vector) or an environment id, which is
    made for the check and closed again. ``what`` names ``obj`` in the message (default:
    ``"dataset"`` for datasets, ``"policy"`` otherwise).
    """
    if isinstance(env, str):
        from ckil.envs.registry import make_env

        made = make_env(env)
        try:
            check_compatible(obj, made, what=what, error=error)
        finally:
            made.close()
        return
    import gymnasium as gym

    if what is None:
        what = "dataset" if hasattr(obj, "episodes") else "policy"
    obs_space = getattr(env, "single_observation_space", env.observation_space)
    act_space = getattr(env, "single_action_space", env.action_space)
    name = getattr(getattr(env, "spec", None), "id", None) or type(env).__name__
    if not isinstance(act_space, gym.spaces.Discrete):
        raise error(f"environment {name} has a non-discrete action space {act_space}")
    n = int(act_space.n)
    if int(obj.n_actions) != n:
        raise error(f"{what} has {int(obj.n_actions)} actions but environment {name} has {n}")
    obs_dim = getattr(obj, "obs_dim", None)
    d = int(np.prod(obs_space.shape)) if obs_space.shape else 1
    if obs_dim is not None and int(obs_dim) != d:
        raise error(f"{what} observations have dimension {obs_dim} but environment {name} has {d}")
