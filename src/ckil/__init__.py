"""ckil: strictly batch imitation learning.

The top-level package is deliberately light: importing ``ckil`` imports neither torch nor
gymnasium. Sub-packages are imported on first attribute access.
"""

from __future__ import annotations

import importlib
from typing import Any

from ckil.errors import CkilError, ConfigError, DataError, DivergenceError, FormatError

__version__ = "0.1.0"

_LAZY = {
    "Dataset": "ckil.data",
    "Episode": "ckil.data",
    "load_dataset": "ckil.data",
    "save_dataset": "ckil.data",
    "collect": "ckil.experts",
    "get_expert": "ckil.experts",
    "evaluate": "ckil.evaluation",
    "make_learner": "ckil.algorithms",
    "available_algorithms": "ckil.algorithms",
    "load_policy": "ckil.policies",
}

__all__ = [
    "CkilError",
    "ConfigError",
    "DataError",
    "DivergenceError",
    "FormatError",
    "__version__",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ckil' has no attribute {name!r}")
