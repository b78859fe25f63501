"""Record a policy's interaction with a gymnasium environment as a Dataset."""

from __future__ import annotations

import hashlib
from collections.abc import Callable

import numpy as np

from tether.data.dataset import Dataset
from tether.data.spaces import Discrete, space_from_gymnasium
from tether.extras import require_env
from tether.progress import Progress

# policy(observation, rng) -> (action, probability of that action, or None if unknown)
Policy = Callable[[np.ndarray, np.random.Generator], tuple[object, float | None]]


def seed_of(label: str) -> int:
    """A 31-bit seed from a label, the same on every machine and Python (unlike hash())."""
    return int.from_bytes(hashlib.sha256(label.encode()).digest()[:4], "big") & 0x7FFF_FFFF


def uniform_policy(space) -> Policy:
    """Uniformly random actions of a tether action space, with their probabilities."""
    if isinstance(space, Discrete):
        return lambda obs, rng: (int(rng.integers(space.n)), 1.0 / space.n)
    low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
    return lambda obs, rng: (rng.uniform(low, high).astype(np.float32), None)


def rollouts(env_id: str, policy: Policy | None = None, *, episodes: int | None = None,
             steps: int | None = None, seed: int = 0, max_episode_steps: int | None = None,
             metadata: dict | None = None, label: str | None = None, progress: bool = True) -> Dataset:
    """Run `policy` (default: uniform) for whole episodes from env seeds seed, seed + 1, ...

    It stops after `episodes` episodes, or after the episode in which the step count reaches
    `steps`, whichever comes first (at least one of the two must be given). The policy's
    Generator is seeded with `seed` too, so the same arguments give the same dataset. The
    environment's time limit becomes `timeouts` and its termination `terminals`; when both are set
    on one step, the termination wins (the episode really ended). Progress (tether.progress) is
    shown as `label` (default: "rollouts in ENV_ID").
    """
    import gymnasium as gym

    if episodes is None and steps is None:
        raise ValueError("rollouts needs episodes=, steps= or both")
    require_env(env_id)
    env = gym.make(env_id, max_episode_steps=max_episode_steps)
    space = space_from_gymnasium(env.action_space)
    policy = policy or uniform_policy(space)
    rng = np.random.default_rng(seed)
    obs_l, act_l, rew_l, next_l, term_l, tout_l, prob_l = ([] for _ in range(7))
    e = 0
    shown = Progress(label or f"rollouts in {env_id}", episodes if steps is None else steps,
                     unit="episodes" if steps is None else "steps", enabled=progress)
    try:
        with shown as advance:
            while (episodes is None or e < episodes) and (steps is None or len(obs_l) < steps):
                obs, _ = env.reset(seed=seed + e)
                e += 1
                before = len(obs_l)
                while True:
                    action, prob = policy(np.asarray(obs, np.float32), rng)
                    nxt, reward, terminated, truncated, _ = env.step(action)
                    obs_l.append(obs)
                    act_l.append(action)
                    rew_l.append(reward)
                    next_l.append(nxt)
                    term_l.append(terminated)
                    tout_l.append(truncated and not terminated)
                    prob_l.append(prob)
                    obs = nxt
                    if terminated or truncated:
                        break
                # per episode; the last one may run past `steps`, the count stops there
                advance(1 if steps is None else min(len(obs_l), steps) - min(before, steps))
    finally:
        env.close()
    probs = None if any(p is None for p in prob_l) else np.asarray(prob_l, np.float32)
    n = len(obs_l)
    return Dataset.from_transitions(
        np.asarray(obs_l, np.float32).reshape(n, -1),
        np.asarray(act_l),
        np.asarray(rew_l, np.float32),
        np.asarray(next_l, np.float32).reshape(n, -1),
        np.asarray(term_l),
        np.asarray(tout_l),
        space,
        behavior_probs=probs,
        metadata={"source": "tether.envs.collect", "env_id": env_id,
                  "description": f"{e} episodes from seed {seed}", **(metadata or {})},
        origin=env_id,
    )
