"""Environment ids the paper uses, short aliases, and the evaluation variants.

Variants
--------
``"normal"``
    The unmodified Gymnasium environment.
``"start_shift"`` (LunarLander-v3 only; the paper's Table 2)
    After Gymnasium's own reset (which spawns the lander at the top centre, x = 10 in Box2D
    world units where the viewport spans 0..20, and applies a random initial push), the
    lander body and both legs are translated rigidly to x = ``START_SHIFT_X``, height
    unchanged. Velocities, the random push and the terrain are kept. No environment step is
    spent: a pure translation changes only the x coordinate of the observation, so the
    returned observation is the reset's with ``obs[0]`` moved by ``dx / (W / 2)`` (W = 20),
    exactly what the environment computes from the moved body. The paper says only "near
    the top-left corner", "drawing inspiration from" IQ-Learn; IQ-Learn's reference code
    (Div99/IQ-Learn) has no shifted LunarLander (its only shifted environments are the
    PointMaze left/right pair), so the shift is a parameter (``start_shift_x`` of
    :func:`make_env`) and its default is justified in docs/benchmark.md.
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


def _start_shift(env: Any, x: float) -> Any:
    """Wrap LunarLander so that every reset moves the lander to world x = ``x`` (module doc)."""
    import gymnasium as gym
    from gymnasium.envs.box2d.lunar_lander import SCALE, VIEWPORT_W

    half_w = VIEWPORT_W / SCALE / 2

    class StartShift(gym.Wrapper):  # type: ignore[type-arg]
        def reset(self, **kwargs: Any) -> Any:
            obs, info = self.env.reset(**kwargs)
            u: Any = self.env.unwrapped
            dx = x - u.lander.position[0]
            for body in [u.lander, *u.legs]:
                bx, by = body.position
                body.position = (bx + dx, by)
            obs = np.array(obs, copy=True)
            obs[0] = (u.lander.position[0] - half_w) / half_w
            return obs, info

    return StartShift(env)


def make_env(
    env_id: str, variant: str = "normal", *, start_shift_x: float = START_SHIFT_X, **kwargs: Any
) -> Any:
    """Create one Gymnasium environment, optionally in an evaluation variant.

    ``start_shift_x``: the lander's start x (world units, 0..20, helipad at 10) in the
    ``start_shift`` variant."""
    import gymnasium as gym

    env_id = resolve_env_id(env_id)
    if variant not in VARIANTS:
        raise CkilError(f"unknown environment variant {variant!r}; known: {', '.join(VARIANTS)}")
    if not 0.0 < start_shift_x < 20.0:
        raise CkilError(f"start_shift_x must lie inside the viewport (0, 20), got {start_shift_x}")
    env = gym.make(env_id, **kwargs)
    if variant == "start_shift":
        if not env_id.startswith("LunarLander"):
            env.close()
            raise CkilError(f"variant 'start_shift' exists only for LunarLander, not {env_id}")
        env = _start_shift(env, start_shift_x)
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
