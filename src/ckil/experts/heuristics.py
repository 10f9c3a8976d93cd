"""Hand-written experts for the four paper environments, vectorised over a batch.

Measured over 300 episodes (reset seeds 10,000-10,299, deterministic actions;
``ckil evaluate --expert heuristic --env ENV`` re-measures them):

=================  ============================================  ===================  ===========
environment        rule                                          mean ± std return    mean length
=================  ============================================  ===================  ===========
CartPole-v1        push right iff θ + 0.5·θ̇ + 0.05·ẋ > 0          500.00 ± 0.00        500.0
Acrobot-v1         torque +1 iff the first link's θ̇₁ < 0, else -1  -83.84 ± 17.52       84.8
LunarLander-v3     Gymnasium's shipped heuristic (vectorised)     245.34 ± 86.34       250.2
MountainCar-v0     push in the direction of the velocity          -119.36 ± 3.75       119.4
=================  ============================================  ===================  ===========

With epsilon = 0.05 (the paper's MountainCar data) the MountainCar expert scores
-120.50 ± 9.69 (its card in ``experts/zoo``).
"""

from __future__ import annotations

import numpy as np

from ckil.policies import PolicyBase, as_batch

__all__ = ["HEURISTICS", "HeuristicExpert"]


def cartpole_rule(s: np.ndarray) -> np.ndarray:
    x_dot, theta, theta_dot = s[:, 1], s[:, 2], s[:, 3]
    return (theta + 0.5 * theta_dot + 0.05 * x_dot > 0).astype(np.int64)


def acrobot_rule(s: np.ndarray) -> np.ndarray:
    # Energy pumping: torque +1 while the first link swings with negative angular velocity,
    # -1 otherwise (the joint torque then pumps energy into the swing).
    dtheta1 = s[:, 4]
    return np.where(dtheta1 < 0, 2, 0).astype(np.int64)


def lunarlander_rule(s: np.ndarray) -> np.ndarray:
    # The control law of gymnasium.envs.box2d.lunar_lander.heuristic, discrete actions,
    # written for a batch.
    angle_targ = np.clip(s[:, 0] * 0.5 + s[:, 2] * 1.0, -0.4, 0.4)
    hover_targ = 0.55 * np.abs(s[:, 0])
    angle_todo = (angle_targ - s[:, 4]) * 0.5 - s[:, 5] * 1.0
    hover_todo = (hover_targ - s[:, 1]) * 0.5 - s[:, 3] * 0.5
    contact = (s[:, 6] > 0) | (s[:, 7] > 0)
    angle_todo = np.where(contact, 0.0, angle_todo)
    hover_todo = np.where(contact, -s[:, 3] * 0.5, hover_todo)
    a = np.zeros(s.shape[0], np.int64)
    a = np.where(angle_todo > 0.05, 1, a)
    a = np.where(angle_todo < -0.05, 3, a)
    a = np.where((hover_todo > np.abs(angle_todo)) & (hover_todo > 0.05), 2, a)
    return a.astype(np.int64)


def mountaincar_rule(s: np.ndarray) -> np.ndarray:
    return np.where(s[:, 1] >= 0, 2, 0).astype(np.int64)


HEURISTICS = {
    "CartPole-v1": (cartpole_rule, 2, 4),
    "Acrobot-v1": (acrobot_rule, 3, 6),
    "LunarLander-v3": (lunarlander_rule, 4, 8),
    "MountainCar-v0": (mountaincar_rule, 3, 2),
}


class HeuristicExpert(PolicyBase):
    """A deterministic rule as a :class:`~ckil.policies.Policy` (one-hot probabilities)."""

    def __init__(self, env_id: str) -> None:
        self.env_id = env_id
        self.rule, self.n_actions, self.obs_dim = HEURISTICS[env_id]

    def action_probabilities(self, obs: np.ndarray) -> np.ndarray:
        x, _ = as_batch(obs, self.obs_dim)
        return np.eye(self.n_actions)[self.rule(x)]
