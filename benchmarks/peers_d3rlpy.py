"""The d3rlpy side of benchmarks/peers.py: run in its own venv (.venv-peers, d3rlpy 2.8.1 on a CPU
torch), it trains one algorithm on the .npz that peers.py wrote, times windows of updates, rolls
the greedy policy out and writes one JSON file. It imports nothing from tether."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import time

import numpy as np


def build(algo: str, cfg: dict, hidden: list[int], scaler: dict | None, action_bounds,
          reward_scale: float | None = None):
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.preprocessing import (
        MinMaxActionScaler,
        MultiplyRewardScaler,
        StandardObservationScaler,
    )

    enc = VectorEncoderFactory(hidden_units=list(hidden))
    common = {"actor_encoder_factory": enc, "critic_encoder_factory": enc}
    if algo == "iql":
        common["value_encoder_factory"] = enc
    if scaler is not None:  # the statistics peers.py computed, the ones tether uses
        common["observation_scaler"] = StandardObservationScaler(
            mean=np.asarray(scaler["mean"]), std=np.asarray(scaler["std"]))
    if reward_scale is not None:  # the factor peers.py computed, the one tether's run uses
        common["reward_scaler"] = MultiplyRewardScaler(multiplier=reward_scale)
    low, high = action_bounds
    common["action_scaler"] = MinMaxActionScaler(minimum=np.asarray(low), maximum=np.asarray(high))
    config = {"iql": d3rlpy.algos.IQLConfig, "cql": d3rlpy.algos.CQLConfig,
              "td3bc": d3rlpy.algos.TD3PlusBCConfig}[algo]
    return config(**cfg, **common).create(device="cpu:0")


def peak_rss_mb() -> float:
    """This process's peak resident memory: VmHWM, the high-water mark of its own address space.
    Not ru_maxrss, which execve keeps from the forked parent: a worker started by an orchestrator
    that holds a large dataset would report the orchestrator's peak."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 1024


def dataset(path: str):
    import d3rlpy

    z = np.load(path)
    # timeouts kept apart from terminals: a timeout bootstraps, a terminal does not
    return d3rlpy.dataset.MDPDataset(
        observations=z["observations"], actions=z["actions"], rewards=z["rewards"],
        terminals=z["terminals"].astype(np.float32), timeouts=z["timeouts"].astype(np.float32),
        action_space=d3rlpy.ActionSpace.CONTINUOUS,
    ), (z["action_low"], z["action_high"])


def rollouts(act, env_id: str, episodes: int, seed: int, max_steps: int = 100_000) -> list[float]:
    """As tether.rollouts.evaluate: one sync vector env, env seeds seed, seed + 1, ..., each
    sub-environment's first episode counted."""
    import gymnasium as gym

    env = gym.make_vec(env_id, num_envs=episodes, vectorization_mode="sync")
    try:
        obs, _ = env.reset(seed=[seed + e for e in range(episodes)])
        returns, finished = np.zeros(episodes), np.zeros(episodes, bool)
        for _ in range(max_steps):
            obs, reward, terminated, truncated, _ = env.step(act(np.asarray(obs, np.float32)))
            returns += np.where(finished, 0.0, reward)
            finished |= terminated | truncated
            if finished.all():
                return returns.tolist()
        raise RuntimeError(f"{env_id}: episodes did not end within {max_steps} steps")
    finally:
        env.close()


def env_check(env_id: str, seed: int, steps: int = 1000) -> dict:
    """A fixed action sequence from a fixed reset: the same digest on both sides means both
    venvs' gymnasium + MuJoCo step the same environment."""
    import gymnasium as gym

    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    actions = np.random.default_rng(0).uniform(env.action_space.low, env.action_space.high,
                                               (steps,) + env.action_space.shape)
    total, h = 0.0, hashlib.sha256()
    for a in actions.astype(np.float32):
        obs, r, term, trunc, _ = env.step(a)
        total += float(r)
        h.update(np.asarray(obs, np.float64).tobytes())
        if term or trunc:
            break
    env.close()
    return {"return": total, "obs_sha256": h.hexdigest()[:16]}


def versions() -> dict:
    from importlib.metadata import version

    import torch

    return {"d3rlpy": version("d3rlpy"), "torch": torch.__version__, "torch_cuda": torch.version.cuda,
            "torch_threads": torch.get_num_threads(), "gymnasium": version("gymnasium"),
            "mujoco": version("mujoco"), "numpy": np.__version__}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--data", required=True)
    p.add_argument("--algo", required=True, choices=["iql", "cql", "td3bc"])
    p.add_argument("--config", required=True, help="JSON: the d3rlpy config's own arguments")
    p.add_argument("--hidden", required=True, help="comma-separated hidden widths")
    p.add_argument("--scaler", default=None, help="JSON {mean, std} for StandardObservationScaler")
    p.add_argument("--reward-scale", type=float, default=None, help="MultiplyRewardScaler's factor")
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--window", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env-id", required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--eval-seed", type=int, default=1_000_000)
    p.add_argument("--torch-threads", type=int, default=0, help="0: torch's default")
    p.add_argument("--json-out", required=True)
    a = p.parse_args()

    import d3rlpy
    import torch
    from d3rlpy.logging import NoopAdapterFactory

    if a.torch_threads > 0:
        torch.set_num_threads(a.torch_threads)
    d3rlpy.seed(a.seed)
    t0 = time.perf_counter()
    data, bounds = dataset(a.data)
    algo = build(a.algo, json.loads(a.config), [int(h) for h in a.hidden.split(",")],
                 json.loads(a.scaler) if a.scaler else None, bounds, a.reward_scale)
    marks: list[tuple[int, float]] = []

    def callback(_algo, _epoch, total_step):  # called after every update
        if total_step % a.window == 0:
            marks.append((total_step, time.perf_counter()))

    t_fit = time.perf_counter()
    algo.fit(data, n_steps=a.steps, n_steps_per_epoch=a.steps, logger_adapter=NoopAdapterFactory(),
             show_progress=False, save_interval=a.steps + 1, callback=callback)
    t_end = time.perf_counter()
    peak_mb = peak_rss_mb()  # before the rollouts
    # window i spans marks[i-1] → marks[i]; the first window (from fit's start) is warm-up
    windows = [(s1 - s0) / (t1 - t0_) for (s0, t0_), (s1, t1) in zip(marks, marks[1:], strict=False)]
    returns = rollouts(algo.predict, a.env_id, a.episodes, a.eval_seed)
    out = {
        "library": "d3rlpy", "algo": a.algo, "steps": a.steps,
        "window_steps_per_s": windows,
        "steps_per_s": statistics.median(windows) if windows else None,
        "setup_s": t_fit - t0, "fit_s": t_end - t_fit,
        "first_window_s": marks[0][1] - t_fit if marks else None,
        "peak_rss_mb": peak_mb,
        "transitions": int(data.transition_count), "episodes_in_buffer": len(data.episodes),
        "returns": returns, "env_check": env_check(a.env_id, a.eval_seed),
        "versions": versions(), "pid": os.getpid(),
    }
    with open(a.json_out, "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
