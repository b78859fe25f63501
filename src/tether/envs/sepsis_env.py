"""The ICU-Sepsis MDP (tether.envs.sepsis) as a gymnasium environment, registered as
`tether/ICUSepsis-v0` when this module is imported; `gym.make(sepsis.GYM_ID)` imports it itself.

Apart from tether.envs.sepsis so that naming and generating the datasets never imports gymnasium.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from tether.envs import sepsis


class ICUSepsisEnv(gym.Env):
    """Observations are the state's 47 clinical features (float32), actions Discrete(25) (5
    IV-fluid × 5 vasopressor levels, as the paper numbers them), reward 1 on the step into
    survival, terminated at death or survival. `info["state"]` is the state id (0..715) and
    `info["sofa"]` its SOFA score. Registered with a time limit of MAX_EPISODE_STEPS (500) steps (a
    truncation) that no policy's episodes reach in practice."""

    metadata = {"render_modes": []}

    def __init__(self):
        self.model = sepsis.mdp()
        every = self.model.features.astype(np.float32)  # with the terminal states' zeros
        self.observation_space = gym.spaces.Box(every.min(axis=0), every.max(axis=0),
                                                shape=(sepsis.N_FEATURES,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(sepsis.N_ACTIONS)
        self._initial = np.cumsum(self.model.initial)
        self.state = -1

    def _observe(self) -> tuple[np.ndarray, dict]:
        s = self.state
        obs = self.model.features[s].astype(np.float32)  # the terminal states' features are 0
        return obs, {"state": s, "sofa": float(self.model.sofa[s])}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = int(sepsis.draw(self._initial, self.np_random.random(1))[0])
        return self._observe()

    def step(self, action):
        if not 0 <= self.state < sepsis.LIVE:
            raise RuntimeError("step() after the episode ended (or before reset()): call reset()")
        if not self.action_space.contains(action):
            raise ValueError(f"actions are 0..{sepsis.N_ACTIONS - 1}, got {action!r}")
        s, a = self.state, int(action)
        cum = np.cumsum(self.model.transitions[s, a])
        s2 = int(sepsis.draw(cum, self.np_random.random(1))[0])
        self.state = s2
        obs, info = self._observe()
        ended = s2 in (sepsis.DEATH, sepsis.SURVIVAL)
        return obs, float(self.model.rewards[s, a, s2]), ended, False, info


if sepsis.ENV_ID not in gym.registry:
    gym.register(sepsis.ENV_ID, entry_point=ICUSepsisEnv,
                 max_episode_steps=sepsis.MAX_EPISODE_STEPS)
