"""Maintainer script: train the SAC behaviour policies of the continuous benchmark suite and write
the assets it generates its sets from (src/tether/envs/assets/KEY-policies.npz and
KEY-medium-replay.parquet). Run once per environment; the library only reads what this writes.

    python tools/train_behaviour.py train hopper /tmp/behaviour [STEPS]   # the SAC run
    python tools/train_behaviour.py select hopper /tmp/behaviour          # choose, write the assets

After new assets, regenerate the suite's recorded digests and reference returns with
benchmarks/suite.py and paste its rows into tether/envs/suite.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
from pathlib import Path

import numpy as np

from tether import algos
from tether.atomic import atomic_write
from tether.data import Dataset
from tether.data.spaces import space_from_gymnasium
from tether.envs.collect import rollouts, seed_of
from tether.envs.continuous import ASSETS, CONTROL, REFERENCE_EPISODES, ActorPolicy, load_layers

SNAPSHOT_EPISODES = 10  # episodes behind each snapshot's return when the levels are chosen
MEDIUM_FRACTION = 1 / 3  # of the way from random to expert (D4RL: a third of the expert's return)


def actor_layers(state) -> list[tuple[np.ndarray, np.ndarray]]:
    """One seed's SAC actor (seed axis already removed) as (kernel, bias) pairs."""
    from tether.algos.nets import mlp_layers

    return mlp_layers({"params": state.params["actor"]["params"]["MLP_0"]})


def save_layers(path: Path, named: dict[str, list[tuple[np.ndarray, np.ndarray]]], info: dict) -> None:
    """The format tether.envs.continuous.load_layers reads: NAME/I/w and NAME/I/b, plus info."""
    arrays = {f"{name}/{i}/{part}": arr for name, layers in named.items()
              for i, (w, b) in enumerate(layers) for part, arr in (("w", w), ("b", b))}
    buf = io.BytesIO()
    np.savez_compressed(buf, info=np.asarray(json.dumps(info)), **arrays)
    atomic_write(path, buf.getvalue())


def train_behaviour(key: str, out: Path, steps: int | None = None, seed: int = 0) -> Path:
    """The SAC behaviour run of CONTROL[key] (SAC's defaults): writes OUT/KEY-run.npz (the actor
    snapshots and the training returns) and OUT/KEY-replay.npz (every transition, in order)."""
    import jax

    from tether.online import train_online

    env = CONTROL[key]
    steps = env.train_steps if steps is None else steps
    snapshots: dict[str, list] = {}
    kept: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next", "term", "cut", "valid")}

    out.mkdir(parents=True, exist_ok=True)
    returns: list = []

    def save(steps_done: int) -> None:
        # written at every snapshot, so a run stopped early keeps what it reached
        info = {"env_id": env.env_id, "steps": steps_done, "planned_steps": steps, "seed": seed,
                "algo": "sac", "config": dataclasses.asdict(algos.get("sac", "continuous").make_config()),
                "returns_during_training": returns}
        save_layers(out / f"{key}-run.npz", snapshots, info)
        buf = io.BytesIO()
        np.savez_compressed(buf, **{k: np.concatenate(v) for k, v in kept.items()})
        atomic_write(out / f"{key}-replay.npz", buf.getvalue())

    def on_chunk(c) -> None:
        for k, arr in zip(("obs", "act", "rew", "next", "term"), c.rows, strict=True):
            kept[k].append(arr[0])
        kept["cut"].append(c.truncated[0])
        kept["valid"].append(c.valid[0])
        returns.append((c.step, c.lines[0].get("episode_return")))
        if c.step % env.snapshot_every == 0:
            snapshots[f"step{c.step}"] = actor_layers(jax.tree.map(lambda x: np.asarray(x[0]), c.state))
            save(c.step)
        print(f"{key} {c.step} episode_return {c.lines[0].get('episode_return')}", flush=True)

    train_online(env.env_id, "sac", steps=steps, seed=seed, chunk_size=min(1000, env.snapshot_every),
                 learning_starts=env.learning_starts, progress=False, on_chunk=on_chunk)
    return out / f"{key}-run.npz"


def select(key: str, work: Path) -> dict:
    """Choose the expert and medium snapshots of a behaviour run and write the assets."""
    import gymnasium as gym

    env = CONTROL[key]
    named, info = load_layers(work / f"{key}-run.npz")
    random_return = float(rollouts(env.env_id, None, episodes=REFERENCE_EPISODES,
                                   seed=seed_of(f"{key}-reference-v0")).episode_returns.mean())
    steps = sorted(named, key=lambda s: int(s.removeprefix("step")))
    bounds = env.action_bounds()
    returns = {s: float(rollouts(env.env_id, ActorPolicy(named[s], *bounds), episodes=SNAPSHOT_EPISODES,
                                 seed=seed_of(f"{key}-select")).episode_returns.mean()) for s in steps}
    expert = max(steps, key=lambda s: (returns[s], int(s.removeprefix("step"))))
    target = random_return + MEDIUM_FRACTION * (returns[expert] - random_return)
    before = steps[: steps.index(expert) + 1]
    medium = min(before, key=lambda s: abs(returns[s] - target))
    chosen = {"expert": {"step": int(expert.removeprefix("step")), "return": returns[expert]},
              "medium": {"step": int(medium.removeprefix("step")), "return": returns[medium],
                         "target": target},
              "random_return": random_return,
              "snapshot_returns": {s: returns[s] for s in steps},
              "snapshot_episodes": SNAPSHOT_EPISODES, "training": info}
    ASSETS.mkdir(exist_ok=True)
    save_layers(env.policies_file, {"expert": named[expert], "medium": named[medium]}, chosen)

    with np.load(work / f"{key}-replay.npz") as z:
        rows = {k: z[k] for k in z.files}
    upto = chosen["medium"]["step"]
    keep = rows["valid"][:upto].astype(bool)
    space = space_from_gymnasium(gym.make(env.env_id).action_space)
    term = rows["term"][:upto][keep].astype(bool)
    replay = Dataset.from_transitions(
        rows["obs"][:upto][keep], rows["act"][:upto][keep].astype(np.float32),
        rows["rew"][:upto][keep], rows["next"][:upto][keep], term,
        rows["cut"][:upto][keep].astype(bool) & ~term, space,
        metadata={"source": "tether.envs.continuous", "env_id": env.env_id,
                  "description": f"the SAC behaviour run's replay buffer, steps 0–{upto}"},
        origin=f"{key}-medium-replay-v0")
    replay.validate()
    replay.save(env.replay_file)
    return chosen


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("train", "select"))
    parser.add_argument("key", choices=sorted(CONTROL))
    parser.add_argument("work", type=Path, help="folder for the run's snapshots and replay buffer")
    parser.add_argument("steps", type=int, nargs="?", help="environment steps (train only)")
    args = parser.parse_args(argv)
    if args.what == "train":
        train_behaviour(args.key, args.work, args.steps)
    else:
        print(json.dumps(select(args.key, args.work), indent=1)[:4000])


if __name__ == "__main__":
    main()
