"""The continuous-action benchmark suite: Pendulum-v1 (small sets, for tests) and MuJoCo's
Hopper-v5, HalfCheetah-v5 and Walker2d-v5, with SAC behaviour policies trained here.

D4RL's MuJoCo sets cannot be downloaded here, so tether builds the same kind of suite itself. A SAC
run per environment (tools/train_behaviour.py, run once by a maintainer) snapshots its actor every
`snapshot_every` steps, keeps the best snapshot as `expert` and the one whose return is closest to a
third of the way from random to expert as `medium`, and cuts that run's replay buffer at the medium
snapshot as `medium-replay`. The two actors (as arrays, run with NumPy) and the buffer ship in
src/tether/envs/assets/, so every set regenerates from its name: `random` (uniform actions), `medium`
and `expert` (the actor's own tanh-Gaussian samples), `medium-replay` (the buffer as it was) and
`medium-expert` (the medium set followed by the expert set). The MuJoCo environments need the
mujoco extra; the Pendulum sets and every medium-replay set do not.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tether.data.dataset import Dataset, load_file
from tether.envs.collect import rollouts, seed_of
from tether.extras import require_env

ASSETS = Path(__file__).parent / "assets"
LEVELS = ("random", "medium", "medium-replay", "expert", "medium-expert")
REFERENCE_EPISODES = 100  # episodes behind each reference return


@dataclass(frozen=True)
class ControlEnv:
    key: str
    env_id: str
    train_steps: int  # environment steps of the behaviour SAC run
    snapshot_every: int  # steps between its actor snapshots
    learning_starts: int  # uniformly random steps before SAC's first update
    dataset_steps: int  # steps of the random, medium and expert sets (whole episodes)
    # mean returns over REFERENCE_EPISODES of uniform actions and of the expert, measured by
    # `reference_returns`; normalized scores are 100·(R − random)/(expert − random)
    random_return: float = math.nan
    expert_return: float = math.nan
    levels = LEVELS

    def normalized_score(self, returns):
        return 100.0 * (np.asarray(returns) - self.random_return) / (
            self.expert_return - self.random_return)

    @property
    def policies_file(self) -> Path:
        return ASSETS / f"{self.key}-policies.npz"

    @property
    def replay_file(self) -> Path:
        return ASSETS / f"{self.key}-medium-replay.parquet"

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        import gymnasium as gym

        require_env(self.env_id)
        space = gym.make(self.env_id).action_space
        return space.low.astype(np.float32), space.high.astype(np.float32)

    def policy(self, level: str, stochastic: bool = True) -> ActorPolicy:
        named, _ = load_layers(self.policies_file)
        return ActorPolicy(named[level], *self.action_bounds(), stochastic=stochastic)

    def selection(self) -> dict:
        """What `select` measured and chose (the snapshots' returns, the chosen steps)."""
        return load_layers(self.policies_file)[1]

    # -------------------------------------------------------------- what suite.py asks a family

    def generate(self, name: str, level: str, steps: int | None, seed_of) -> Dataset:
        target = self.dataset_steps if steps is None else steps
        if level == "random":
            return rollouts(self.env_id, None, steps=target, seed=seed_of(name), label=f"generating {name}")
        if level in ("medium", "expert"):
            return rollouts(self.env_id, self.policy(level), steps=target, seed=seed_of(name),
                            label=f"generating {name}")
        if level == "medium-replay":
            ds = load_file(self.replay_file)
            if steps is not None:
                ends = np.asarray(ds.episode_ends)
                ds = ds.first_episodes(int(np.searchsorted(ends, steps)) + 1)
            return ds
        assert level == "medium-expert", level
        share = None if steps is None else math.ceil(steps / 2)
        parts = [self.generate(f"{self.key}-{lv}-v0", lv, share, seed_of) for lv in ("medium", "expert")]
        return Dataset.concatenate(parts, origin=name)

    def describe_level(self, level: str) -> str:
        sel = self.selection() if self.policies_file.is_file() else {}
        at = {lv: sel.get(lv, {}).get("step", "?") for lv in ("medium", "expert")}
        return {
            "random": "uniformly random actions",
            "medium": f"the SAC behaviour run's actor at step {at['medium']} (the snapshot whose "
                      f"return is closest to a third of the way from random to expert), sampling its "
                      f"own tanh-Gaussian",
            "expert": f"the SAC behaviour run's best actor snapshot (step {at['expert']} of "
                      f"{self.train_steps}), sampling its own tanh-Gaussian",
            "medium-replay": f"the SAC behaviour run's replay buffer up to the medium snapshot "
                             f"(steps 0–{at['medium']}: uniform actions for the first "
                             f"{self.learning_starts}, then the learning actor's samples)",
            "medium-expert": "the medium set followed by the expert set",
        }[level]

    def behaviour_label(self, level: str) -> str:
        if level == "random":
            return "uniform"
        sel = self.selection() if self.policies_file.is_file() else {}
        at = {lv: sel.get(lv, {}).get("step", "?") for lv in ("medium", "expert")}
        return {"medium": f"SAC @{at['medium']}", "expert": f"SAC @{at['expert']}",
                "medium-replay": f"SAC buffer ≤{at['medium']}",
                "medium-expert": f"SAC @{at['medium']} + @{at['expert']}"}[level]

    def extra_metadata(self, level: str) -> dict:
        return {"behavior": "sac" if level != "random" else "uniform"}


CONTROL = {
    "pendulum": ControlEnv("pendulum", "Pendulum-v1", 20_000, 1_000, 1_000, 20_000,
                           random_return=-1213.9491660131537, expert_return=-141.57227788791963),
    "hopper": ControlEnv("hopper", "Hopper-v5", 100_000, 10_000, 5_000, 1_000_000,
                         random_return=22.847419862865937, expert_return=797.4199759274721),
    "halfcheetah": ControlEnv("halfcheetah", "HalfCheetah-v5", 100_000, 10_000, 5_000, 1_000_000,
                              random_return=-280.04417372404373, expert_return=4290.626382639187),
    "walker2d": ControlEnv("walker2d", "Walker2d-v5", 100_000, 10_000, 5_000, 1_000_000,
                           random_return=2.48347865957694, expert_return=638.3409348131058),
}


# ---------------------------------------------------------------------- the policies, in NumPy


class ActorPolicy:
    """A tanh-Gaussian SAC actor as arrays: the mean and log std come from one MLP (ReLU between
    layers); u = tanh(mean + std·ε) (stochastic) or tanh(mean) (its mode) in [−1, 1] is mapped
    onto the action bounds as tether.algos.core.from_unit does."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], low, high, stochastic: bool = True):
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in layers]
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        self.stochastic = stochastic
        self.act_dim = self.layers[-1][1].shape[0] // 2

    def mean_log_std(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from tether.algos.nets import LOG_STD_MAX, LOG_STD_MIN  # imported here: it pulls in JAX

        x = np.asarray(obs, np.float32)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0.0)
        mean, log_std = x[..., : self.act_dim], x[..., self.act_dim:]
        return mean, np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def __call__(self, obs: np.ndarray, rng: np.random.Generator):
        """tether.envs.collect's policy interface, (action, None). No density is logged: a
        tanh-squashed density is unbounded where float32 rounds an action onto a bound."""
        mean, log_std = self.mean_log_std(obs)
        u = mean + np.exp(log_std) * rng.standard_normal(mean.shape, np.float32) if self.stochastic else mean
        unit = np.tanh(u).astype(np.float32)
        action = self.low + (unit + np.float32(1.0)) * np.float32(0.5) * (self.high - self.low)
        return np.clip(action, self.low, self.high), None


def load_layers(path: Path) -> tuple[dict[str, list[tuple[np.ndarray, np.ndarray]]], dict]:
    """The named actors ({name: [(kernel, bias), ...]}) and the JSON info of a policies file, as
    tools/train_behaviour.py writes it."""
    with np.load(path) as z:
        info = json.loads(str(z["info"]))
        named: dict[str, dict[int, list]] = {}
        for k in z.files:
            if k != "info":
                name, i, part = k.rsplit("/", 2)
                named.setdefault(name, {}).setdefault(int(i), [None, None])[part == "b"] = z[k]
    return {n: [tuple(layers[i]) for i in sorted(layers)] for n, layers in named.items()}, info


def reference_returns(key: str) -> tuple[float, float]:
    """(uniform random, expert) mean returns over REFERENCE_EPISODES, as CONTROL records them."""
    env = CONTROL[key]
    seed = seed_of(f"{key}-reference-v0")
    return tuple(float(rollouts(env.env_id, policy, episodes=REFERENCE_EPISODES,
                                seed=seed).episode_returns.mean())
                 for policy in (None, env.policy("expert")))

