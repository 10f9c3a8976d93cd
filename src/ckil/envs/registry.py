"""Environment ids the paper uses, short aliases, and the registered evaluation variants.

Variants
--------
A variant is a named change of an environment used only at evaluation time (data always
come from the unmodified environment). Each is an :class:`EnvVariant` registered with
:func:`register_variant`: a name, the environment ids it applies to (``None``: all) and a
function that wraps a freshly made environment. :func:`make_env` and the sweep configs
accept every registered name; :func:`check_variant` is the one compatibility check.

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

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ckil.errors import CkilError

ENV_IDS = ("CartPole-v1", "Acrobot-v1", "MountainCar-v0", "LunarLander-v3")
_ALIASES = {
    "cartpole": "CartPole-v1",
    "acrobot": "Acrobot-v1",
    "mountaincar": "MountainCar-v0",
    "lunarlander": "LunarLander-v3",
    "lunarlander-v2": "LunarLander-v3",
}
START_SHIFT_X = 4.0


@dataclass(frozen=True)
class EnvSpec:
    """An environment resolved once: its Gymnasium id and its spaces. Functions that take an
    environment id accept an ``EnvSpec`` too and then resolve nothing."""

    env_id: str
    obs_dim: int
    n_actions: int

    def __str__(self) -> str:
        return self.env_id


def env_spec(env: str | EnvSpec) -> EnvSpec:
    """Resolve an id or alias once into an :class:`EnvSpec` (cached per id: the spaces are
    read from one environment the first time)."""
    if isinstance(env, EnvSpec):
        return env
    return _env_spec(resolve_env_id(env))


@functools.cache
def _env_spec(env_id: str) -> EnvSpec:
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise CkilError(
                f"{env_id} has a non-discrete action space; ckil needs discrete actions"
            )
        shape = env.observation_space.shape or (1,)
        return EnvSpec(env_id, int(np.prod(shape)), int(env.action_space.n))
    finally:
        env.close()


def resolve_env_id(env_id: str | EnvSpec) -> str:
    """Map an alias (``cartpole``, ``LunarLander-v2``, ...) to a Gymnasium 1.x id.

    Any other registered Gymnasium id with discrete actions is accepted as well; an
    :class:`EnvSpec` is already resolved.
    """
    if isinstance(env_id, EnvSpec):
        return env_id.env_id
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


@dataclass(frozen=True)
class EnvVariant:
    """A named evaluation-time change of an environment.

    ``wrap(env, **options)`` takes a freshly made Gymnasium environment and returns the
    changed one (the identity for ``"normal"``); ``env_ids`` lists the environments it exists
    for (``None``: every environment); ``options`` names the keyword options of
    :func:`make_env` it reads."""

    name: str
    wrap: Callable[..., Any]
    env_ids: tuple[str, ...] | None = None
    description: str = ""
    options: tuple[str, ...] = ()  # keyword options of make_env that ``wrap`` takes

    def applies_to(self, env_id: str) -> bool:
        return self.env_ids is None or env_id in self.env_ids


VARIANTS: dict[str, EnvVariant] = {}


def register_variant(variant: EnvVariant) -> EnvVariant:
    """Add an evaluation variant (a later registration under the same name is refused)."""
    if variant.name in VARIANTS:
        raise CkilError(f"environment variant {variant.name!r} is already registered")
    VARIANTS[variant.name] = variant
    return variant


def check_variant(variant: str, env_id: str) -> EnvVariant:
    """The registered variant ``variant`` for ``env_id`` (an already resolved id), or a
    one-line :class:`CkilError` saying why it cannot be used."""
    if variant not in VARIANTS:
        raise CkilError(f"unknown environment variant {variant!r}; known: {', '.join(VARIANTS)}")
    v = VARIANTS[variant]
    if not v.applies_to(env_id):
        where = ", ".join(v.env_ids or ())
        raise CkilError(f"variant {variant!r} exists only for {where}, not {env_id}")
    return v


register_variant(EnvVariant("normal", lambda env: env, None, "the unmodified environment"))
register_variant(
    EnvVariant(
        "start_shift",
        lambda env, start_shift_x: _start_shift(env, start_shift_x),
        ("LunarLander-v3",),
        "LunarLander with the lander moved to the top-left at reset (the paper's Table 2)",
        options=("start_shift_x",),
    )
)


def make_env(
    env_id: str | EnvSpec,
    variant: str = "normal",
    *,
    start_shift_x: float = START_SHIFT_X,
    **kwargs: Any,
) -> Any:
    """Create one Gymnasium environment, optionally in a registered evaluation variant.

    ``start_shift_x``: the lander's start x (world units, 0..20, helipad at 10) in the
    ``start_shift`` variant."""
    import gymnasium as gym

    env_id = resolve_env_id(env_id)
    v = check_variant(variant, env_id)
    if not 0.0 < start_shift_x < 20.0:
        raise CkilError(f"start_shift_x must lie inside the viewport (0, 20), got {start_shift_x}")
    options = {"start_shift_x": start_shift_x}
    return v.wrap(gym.make(env_id, **kwargs), **{k: options[k] for k in v.options})


def make_env_fn(env_id: str | EnvSpec, variant: str = "normal") -> Callable[[], Any]:
    """A zero-argument factory, as Gymnasium vector environments take."""
    return lambda: make_env(env_id, variant)


def space_info(env_id: str | EnvSpec) -> tuple[int, int]:
    """``(obs_dim, n_actions)`` of an environment; refuses non-discrete action spaces."""
    spec = env_spec(env_id)
    return spec.obs_dim, spec.n_actions
