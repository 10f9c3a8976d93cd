"""Environment ids the paper uses, short aliases, and the evaluation variants.

Variants
--------
``"normal"``
    The unmodified Gymnasium environment.
``"start_shift"`` (LunarLander-v3 only; the paper's Table 2)
    After Gymnasium's own reset (which spawns the lander at the top centre and applies a
    random initial push), the lander body and both legs are translated rigidly to the
    top-left: x = ``START_SHIFT_X`` (in Box2D world units, where the viewport spans 0..20 and
    the helipad is at 10), height unchanged. Velocities, the random push and the terrain are
    kept. The observation returned by ``reset`` is then recomputed by one no-op frame, so the
    first observation is consistent with the moved body. The lander therefore starts at
    observation x ≈ -0.6 instead of 0.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ckil.errors import CkilError

ENV_IDS = ("CartPole-v1", "Acrobot-v1", "MountainCar-v0", "LunarLander-v3")
VARIANTS = ("normal", "start_shift")
_ALIASES = {
    "cartpole": "CartPole-v1",
    "acrobot": "Acrobot-v1",
    "mountaincar": "MountainCar-v0",
    "lunarlander": "LunarLander-v3",
    "lunarlander-v2": "LunarLander-v3",
}
START_SHIFT_X = 4.0


def resolve_env_id(env_id: str) -> str:
    """Map an alias (``cartpole``, ``LunarLander-v2``, ...) to a Gymnasium 1.x id.

    Any other registered Gymnasium id with discrete actions is accepted as well.
    """
    if env_id in ENV_IDS:
        return env_id
    key = env_id.lower()
    if key in _ALIASES:
        return _ALIASES[key]
    for eid in ENV_IDS:
        if eid.lower() == key:
            return eid
    import gymnasium as gym

    if env_id in gym.registry:
        return env_id
    raise CkilError(f"unknown environment {env_id!r}; known: {', '.join(ENV_IDS)}")


def _start_shift(env: Any) -> Any:
    """Wrap LunarLander so that every reset moves the lander to the top-left (module doc)."""
    import gymnasium as gym

    class StartShift(gym.Wrapper):  # type: ignore[type-arg]
        def reset(self, **kwargs: Any) -> Any:
            obs, info = self.env.reset(**kwargs)
            u: Any = self.env.unwrapped
            dx = START_SHIFT_X - u.lander.position[0]
            for body in [u.lander, *u.legs]:
                x, y = body.position
                body.position = (x + dx, y)
            obs, _, _, _, info2 = self.env.step(0)
            info.update(info2)
            return obs, info

    return StartShift(env)


def make_env(env_id: str, variant: str = "normal", **kwargs: Any) -> Any:
    """Create one Gymnasium environment, optionally in an evaluation variant."""
    import gymnasium as gym

    env_id = resolve_env_id(env_id)
    if variant not in VARIANTS:
        raise CkilError(f"unknown environment variant {variant!r}; known: {', '.join(VARIANTS)}")
    env = gym.make(env_id, **kwargs)
    if variant == "start_shift":
        if not env_id.startswith("LunarLander"):
            env.close()
            raise CkilError(f"variant 'start_shift' exists only for LunarLander, not {env_id}")
        env = _start_shift(env)
    return env


def make_env_fn(env_id: str, variant: str = "normal") -> Callable[[], Any]:
    """A zero-argument factory, as Gymnasium vector environments take."""
    return lambda: make_env(env_id, variant)


def space_info(env_id: str) -> tuple[int, int]:
    """``(obs_dim, n_actions)`` of an environment; refuses non-discrete action spaces."""
    import gymnasium as gym

    env = make_env(env_id)
    try:
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise CkilError(
                f"{env_id} has a non-discrete action space; ckil needs discrete actions"
            )
        return int(np.prod(env.observation_space.shape)), int(env.action_space.n)
    finally:
        env.close()
