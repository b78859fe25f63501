"""Roll a run's policies out in a gymnasium environment: every seed's policy, many episodes, one
vectorised environment, each sub-environment's first episode counted."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tether.atomic import atomic_write
from tether.data.spaces import Discrete, space_from_gymnasium
from tether.domains import arguments
from tether.engine import Run, RunFolder
from tether.errors import ConfigError
from tether.extras import require_env
from tether.progress import Progress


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


def check_compatible(run: Run, env, env_id: str = "the environment") -> None:
    """Refuse an environment whose spaces differ from the data the run was trained on."""
    space = space_from_gymnasium(env.single_action_space)
    want = run.spec.action_space
    if space.kind != want.kind:
        raise ConfigError(f"the run acts with {want.kind} actions but {env_id} takes {space.kind} ones")
    obs_shape = env.single_observation_space.shape
    if obs_shape is None or int(np.prod(obs_shape)) != run.spec.obs_dim:
        raise ConfigError(f"the run expects observations of {run.spec.obs_dim} values but {env_id} "
                          f"gives shape {obs_shape}")
    if space != want:
        raise ConfigError(f"the run's action space {want.to_dict()} differs from {env_id}'s {space.to_dict()}")


def env_of(run: Run) -> str:
    """The environment the run's dataset names (its metadata's env_id), or a ConfigError saying
    to name one."""
    ref = run.record.dataset if run.record is not None else None
    env_id = (ref.metadata or {}).get("env_id") if ref is not None else None
    if not isinstance(env_id, str) or not env_id.strip():
        where = run.path or f"the {run.algo.name} run"
        data = f"its dataset {ref.origin}" if ref is not None else "it"
        raise ConfigError(f"{where}: {data} names no environment (no env_id in the metadata); "
                          "give one (--env ID)")
    return env_id


def evaluate(run: Run | str | os.PathLike, env_id: str | None = None, episodes: int = 10, seed: int = 0,
             max_steps: int = 100_000) -> Returns:
    """Mean and spread of the return of every seed's greedy policy of `run` (a Run or a run folder)
    over `episodes` episodes, in `env_id` (default: the environment the run's dataset names, env_of).

    Environment seeds are seed, seed + 1, ... per episode, the same for every policy seed, so seeds
    differ only by their policy.
    """
    if isinstance(run, (str, os.PathLike)):
        run = Run.load(run)
    if not isinstance(run, Run):
        raise ConfigError(f"evaluate takes a run (tether.train's, or a run folder), got {type(run).__name__}")
    episodes, seed, max_steps = arguments(episodes=episodes, seed=seed, max_steps=max_steps).values()
    env_id = env_of(run) if env_id is None else env_id
    n_seeds = run.settings.seeds
    env = make_vector_env(env_id, n_seeds * episodes)
    try:
        check_compatible(run, env, env_id)
        env_seeds = [seed + e for _ in range(n_seeds) for e in range(episodes)]
        obs, _ = env.reset(seed=env_seeds)
        returns = np.zeros(n_seeds * episodes)
        finished = np.zeros(n_seeds * episodes, dtype=bool)
        with Progress(f"evaluate in {env_id}", n_seeds * episodes, unit="episodes") as advance:
            for _ in range(max_steps):
                batch = np.asarray(obs, dtype=np.float32).reshape(n_seeds, episodes, -1)
                actions = run.act(batch)
                actions = actions.reshape((-1,) + actions.shape[2:])  # [S·E] or [S·E, act_dim]
                if isinstance(run.spec.action_space, Discrete):
                    actions = actions.astype(np.int64)
                obs, reward, terminated, truncated, _ = env.step(actions)
                returns += np.where(finished, 0.0, reward)
                ended = (terminated | truncated) & ~finished
                finished |= ended
                if ended.any():
                    advance(int(ended.sum()))
                if finished.all():
                    break
            else:
                raise ConfigError(f"{env_id}: episodes did not end within {max_steps} steps")
    finally:
        env.close()
    return Returns(env_id, run.seeds, returns.reshape(n_seeds, episodes))
