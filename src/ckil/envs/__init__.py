"""Environment ids, the LunarLander start-shift variant and the MountainCar grid."""

from ckil.envs.grid import GridDiscretizer, mountaincar_grid
from ckil.envs.registry import ENV_IDS, VARIANTS, make_env, make_env_fn, resolve_env_id, space_info

__all__ = [
    "ENV_IDS",
    "VARIANTS",
    "GridDiscretizer",
    "make_env",
    "make_env_fn",
    "mountaincar_grid",
    "resolve_env_id",
    "space_info",
]
