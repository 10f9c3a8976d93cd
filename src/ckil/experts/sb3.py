"""Stable-Baselines3 model files as experts (``sb3:path/to/model.zip``; needs ``[sb3]``).

The algorithm class is read from the name (``sb3:ppo:model.zip``) or, if omitted, found by
trying DQN, PPO and A2C in turn. Note that SB3's own zip format may unpickle objects; only
load model files you trust. ckil's own files never do.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ckil.errors import CkilError
from ckil.policies import PolicyBase, as_batch

_ALGOS = ("dqn", "ppo", "a2c")


class SB3Expert(PolicyBase):
    """Wrap an SB3 model: deterministic actions from ``model.predict``, probabilities from
    its action distribution (or one-hot argmax-Q for DQN)."""

    def __init__(
        self, model: Any, obs_dim: int, n_actions: int, obs_normalizer: Any = None
    ) -> None:
        self.model = model
        self.obs_dim = obs_dim
        self.n_actions = n_actions
        self.obs_normalizer = obs_normalizer

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        x, _ = as_batch(obs, self.obs_dim)
        if self.obs_normalizer is not None:
            x = self.obs_normalizer(x)
        return x.astype(np.float32)

    def scores(self, obs: np.ndarray) -> np.ndarray:
        a, _ = self.model.predict(self._obs(obs), deterministic=True)
        return np.eye(self.n_actions)[np.asarray(a, np.int64).reshape(-1)]

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray:
        x = self._obs(obs)
        pol = self.model.policy
        obs_t, _ = pol.obs_to_tensor(x)
        with torch.no_grad():
            if hasattr(pol, "get_distribution"):
                probs = pol.get_distribution(obs_t).distribution.probs
                return probs.cpu().numpy().astype(np.float64)
        return self.scores(obs)


def load_sb3_expert(spec: str, env_id: str | None = None) -> SB3Expert:
    """Load ``sb3:[algo:]path``."""
    try:
        import stable_baselines3 as sb3
    except ImportError:
        raise CkilError("SB3 experts need the [sb3] extra: pip install 'ckil[sb3]'") from None
    rest = spec.split(":", 1)[1]
    algo = None
    if ":" in rest and rest.split(":", 1)[0].lower() in _ALGOS:
        algo, rest = rest.split(":", 1)
    path = Path(rest)
    if not path.exists():
        raise FileNotFoundError(f"SB3 model file not found: {path}")
    candidates = [algo.lower()] if algo else list(_ALGOS)
    errors = []
    for name in candidates:
        cls = getattr(sb3, name.upper())
        try:
            model = cls.load(str(path), device="cpu")
            break
        except Exception as err:  # SB3 raises many kinds of errors for the wrong class
            errors.append(f"{name}: {type(err).__name__}")
    else:
        raise CkilError(f"could not load {path} as an SB3 model ({'; '.join(errors)})")
    obs_dim = int(np.prod(model.observation_space.shape))
    n_actions = int(model.action_space.n)
    return SB3Expert(model, obs_dim, n_actions)
