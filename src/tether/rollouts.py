"""Roll a run's policies out in a gymnasium environment: every seed's policy, many episodes, one
vectorised environment, each sub-environment's first episode counted."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tether.atomic import atomic_write
from tether.data.spaces import Discrete, space_from_gymnasium
from tether.engine import Run, RunFolder
from tether.errors import ConfigError
from tether.extras import require_env


@dataclass(frozen=True)
class Returns:
    """What tether.evaluate measures: each seed's undiscounted episode returns in an environment
    (the off-policy estimates without one are tether.ope.Evaluation)."""

    env_id: str
    seeds: list[int]  # the run's training seeds, one row of `returns` each
    returns: np.ndarray  # [num_seeds, episodes], undiscounted

    @property
    def mean(self) -> np.ndarray:
        return self.returns.mean(axis=1)

    @property
    def std(self) -> np.ndarray:
        return self.returns.std(axis=1)

    @property
    def normalized(self) -> np.ndarray | None:
        """Per seed, the mean return as a normalized score, 100·(R − random)/(expert − random)
        with the benchmark suite's reference returns; None for an environment outside the suite."""
        from tether.envs.suite import normalized_score

        return normalized_score(self.env_id, self.mean)

    def to_dict(self) -> dict:
        out = {
            "env_id": self.env_id,
            "episodes": int(self.returns.shape[1]),
            "seeds": [
                {"seed": s, "mean": float(m), "std": float(d), "returns": r.tolist()}
                for s, m, d, r in zip(self.seeds, self.mean, self.std, self.returns, strict=True)
            ],
            "mean_over_seeds": float(self.mean.mean()),
            "std_over_seeds": float(self.mean.std()),
        }
        normalized = self.normalized
        if normalized is not None:
            from tether.envs.suite import reference

            for row, score in zip(out["seeds"], normalized, strict=True):
                row["normalized"] = float(score)
            out["normalized_over_seeds"] = {"mean": float(normalized.mean()), "std": float(normalized.std()),
                                            "reference_returns": dict(zip(("random", "expert"),
                                                                          reference(self.env_id), strict=True))}
        return out

    def save(self, path: Path) -> bytes:
        """Write the results as JSON to `path` (a run folder: its evaluation.json), atomically."""
        path = Path(path)
        data = json.dumps(self.to_dict(), indent=2).encode()
        if path.is_dir():
            RunFolder(path).write_evaluation(data)
        else:
            atomic_write(path, data)
        return data


def make_vector_env(env_id: str, num_envs: int):
    import gymnasium as gym

    require_env(env_id)
    try:
        # NEXT_STEP: after an episode ends, the following step() only resets that sub-env;
        # the online loop relies on it to keep reset steps out of its replay buffer
        return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                            vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP})
    except gym.error.Error as e:
        raise ConfigError(f"cannot make environment {env_id!r}: {e}") from None


def check_compatible(run: Run, env) -> None:
    """Refuse an environment whose spaces differ from the data the run was trained on."""
    obs_shape = env.single_observation_space.shape
    if obs_shape is None or int(np.prod(obs_shape)) != run.spec.obs_dim:
        raise ConfigError(
            f"the run expects observations of {run.spec.obs_dim} values but the environment "
            f"gives shape {obs_shape}"
        )
    space = space_from_gymnasium(env.single_action_space)
    if space != run.spec.action_space:
        raise ConfigError(
            f"the run's action space {run.spec.action_space.to_dict()} differs from the "
            f"environment's {space.to_dict()}"
        )


def evaluate(run: Run, env_id: str, episodes: int = 10, seed: int = 0, max_steps: int = 100_000) -> Returns:
    """Mean and spread of the return of every seed's greedy policy over `episodes` episodes.

    Environment seeds are seed, seed + 1, ... per episode, the same for every policy seed, so seeds
    differ only by their policy.
    """
    if episodes < 1:
        raise ConfigError(f"episodes must be at least 1, got {episodes}")
    n_seeds = run.settings.seeds
    env = make_vector_env(env_id, n_seeds * episodes)
    try:
        check_compatible(run, env)
        env_seeds = [seed + e for _ in range(n_seeds) for e in range(episodes)]
        obs, _ = env.reset(seed=env_seeds)
        returns = np.zeros(n_seeds * episodes)
        finished = np.zeros(n_seeds * episodes, dtype=bool)
        for _ in range(max_steps):
            batch = np.asarray(obs, dtype=np.float32).reshape(n_seeds, episodes, -1)
            actions = run.act(batch)
            actions = actions.reshape((-1,) + actions.shape[2:])  # [S·E] or [S·E, act_dim]
            if isinstance(run.spec.action_space, Discrete):
                actions = actions.astype(np.int64)
            obs, reward, terminated, truncated, _ = env.step(actions)
            returns += np.where(finished, 0.0, reward)
            finished |= terminated | truncated
            if finished.all():
                break
        else:
            raise ConfigError(f"{env_id}: episodes did not end within {max_steps} steps")
    finally:
        env.close()
    return Returns(env_id, run.seeds, returns.reshape(n_seeds, episodes))
