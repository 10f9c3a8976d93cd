"""Environment ids, the registered evaluation variants (LunarLander start shift) and the
MountainCar grid."""

from ckil.envs.compat import check_compatible
from ckil.envs.grid import GridDiscretizer, mountaincar_grid
from ckil.envs.registry import (
    ENV_IDS,
    VARIANTS,
    EnvSpec,
    EnvVariant,
    check_variant,
    env_spec,
    make_env,
    make_env_fn,
    register_variant,
    resolve_env_id,
    space_info,
)

__all__ = [
    "ENV_IDS",
    "VARIANTS",
    "EnvSpec",
    "EnvVariant",
    "GridDiscretizer",
    "check_compatible",
    "check_variant",
    "env_spec",
    "make_env",
    "make_env_fn",
    "mountaincar_grid",
    "register_variant",
    "resolve_env_id",
    "space_info",
]
