"""Scripted behaviour policies for the benchmark datasets, mixed ε-greedy with uniform actions so
that the probability of every logged action is known exactly.

Plain NumPy, no weights: an expert maps an observation (or a batch of them) to its action.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

# expert(obs) -> action; obs is one observation [obs_dim] or a batch [N, obs_dim]
Expert = Callable[[np.ndarray], np.ndarray]


def cartpole_expert(obs: np.ndarray) -> np.ndarray:
    """Push towards where the pole is falling: pole angle plus half its angular velocity.

    Scores 500 (the time limit) on every seed tried.
    """
    obs = np.asarray(obs, np.float32)
    return (obs[..., 2] + np.float32(0.5) * obs[..., 3] > 0).astype(np.int64)


def acrobot_expert(obs: np.ndarray) -> np.ndarray:
    """Energy pumping: torque in the direction link 2 turns relative to 0.3 × link 1's turning.

    obs = (cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2); action 2 is torque +1, action 0 torque −1.
    Swings up in about 80 steps (return −79.7 ± 21.7 over seeds 1000-1099). Torque with θ̇2 alone
    scores −95 ± 54 there, and with θ̇1 alone it never swings up (−500).
    """
    obs = np.asarray(obs, np.float32)
    return np.where(obs[..., 5] - np.float32(0.3) * obs[..., 4] > 0, 2, 0).astype(np.int64)


@dataclass(frozen=True)
class EpsilonGreedy:
    """With probability ε a uniformly random action, else the expert's.

    The logged action a has probability (1 − ε)·[a == expert(obs)] + ε/n, whichever branch drew it.
    """

    expert: Expert
    n_actions: int
    epsilon: float

    def __post_init__(self):
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon}")

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[int, float]:
        """One step in tether.envs.collect's policy protocol: (action, its probability)."""
        greedy = int(self.expert(obs))
        # ε = 0 and ε = 1 draw nothing they do not need, so their streams stay simple.
        if self.epsilon > 0.0 and (self.epsilon >= 1.0 or rng.random() < self.epsilon):
            action = int(rng.integers(self.n_actions))
        else:
            action = greedy
        return action, self._prob(action == greedy)

    def probs(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The probability of each logged action (float32, as Dataset.behavior_probs stores it)."""
        greedy = self.expert(observations)
        return np.where(np.asarray(actions) == greedy, self._prob(True), self._prob(False)).astype(
            np.float32
        )

    def _prob(self, is_greedy: bool) -> float:
        eps, n = self.epsilon, self.n_actions
        return (1.0 - eps) * float(is_greedy) + eps / n
