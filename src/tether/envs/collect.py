"""Record a policy's interaction with a gymnasium environment as a Dataset."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tether.data.dataset import Dataset
from tether.data.spaces import Discrete, space_from_gymnasium

# policy(observation, rng) -> (action, probability of that action, or None if unknown)
Policy = Callable[[np.ndarray, np.random.Generator], tuple[object, float | None]]


def uniform_policy(space) -> Policy:
    """Uniformly random actions of a tether action space, with their probabilities."""
    if isinstance(space, Discrete):
        return lambda obs, rng: (int(rng.integers(space.n)), 1.0 / space.n)
    low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    return lambda obs, rng: (rng.uniform(low, high).astype(np.float32), None)


def rollouts(env_id: str, policy: Policy | None = None, *, episodes: int, seed: int = 0,
             max_episode_steps: int | None = None) -> Dataset:
    """Run `policy` (default: uniform) for `episodes` episodes from seeds seed, seed + 1, ...

    The environment's time limit becomes `timeouts` and its termination `terminals`; when both
    are set on one step, the termination wins (the episode really ended).
    """
    import gymnasium as gym

    env = gym.make(env_id, max_episode_steps=max_episode_steps)
    space = space_from_gymnasium(env.action_space)
    policy = policy or uniform_policy(space)
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next", "term", "tout", "prob")}
    try:
        for e in range(episodes):
            obs, _ = env.reset(seed=seed + e)
            while True:
                action, prob = policy(np.asarray(obs, np.float32), rng)
                nxt, reward, terminated, truncated, _ = env.step(action)
                for key, value in zip(cols, (obs, action, reward, nxt, terminated,
                                             truncated and not terminated, prob), strict=True):
                    cols[key].append(value)
                obs = nxt
                if terminated or truncated:
                    break
    finally:
        env.close()
    probs = None if any(p is None for p in cols["prob"]) else np.asarray(cols["prob"], np.float32)
    return Dataset.from_transitions(
        np.asarray(cols["obs"], np.float32).reshape(len(cols["obs"]), -1),
        np.asarray(cols["act"]),
        np.asarray(cols["rew"], np.float32),
        np.asarray(cols["next"], np.float32).reshape(len(cols["next"]), -1),
        np.asarray(cols["term"]),
        np.asarray(cols["tout"]),
        space,
        behavior_probs=probs,
        metadata={"source": "tether.envs.collect", "env_id": env_id,
                  "description": f"{episodes} episodes from seed {seed}"},
        origin=env_id,
    )
