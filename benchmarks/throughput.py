"""Training throughput of every algorithm on synthetic data, through the engine's own chunk runner.

steps/s is the median of 3 timed chunks after a compile chunk; compile time is reported apart.
Shapes follow the foundation issue: obs 8, 4 discrete actions, 256×256 MLPs, batch 256, 1 seed.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time

import jax
import numpy as np

from tether import algos
from tether.algos.core import Spec
from tether.data.dataset import Dataset
from tether.data.spaces import Discrete
from tether.train import DeviceData, Settings, _chunk_runner, _init_keys, _init_states

DISCRETE = {"obs_dim": 8, "num_actions": 4, "steps": 100_000}


def synthetic_discrete(obs_dim: int, num_actions: int, steps: int, seed: int = 0) -> Dataset:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(steps, obs_dim)).astype(np.float32)
    term = np.zeros(steps, bool)
    term[199::200] = True
    return Dataset.from_transitions(
        obs, rng.integers(0, num_actions, steps), rng.normal(size=steps).astype(np.float32),
        np.roll(obs, -1, axis=0), term, np.zeros(steps, bool), Discrete(num_actions),
        origin="synthetic",
    )


def measure(name: str, ds: Dataset, batch_size: int, chunk: int, repeats: int = 3) -> dict:
    algo = algos.get(name)
    cfg = algo.make_config({})
    spec = Spec(ds.obs_dim, ds.action_space)
    settings = Settings(steps=chunk, seeds=1, batch_size=batch_size, chunk_size=chunk)
    data = DeviceData.from_dataset(ds)
    run = _chunk_runner(algo, cfg, spec, batch_size)
    carry = (_init_states(algo, spec, cfg, settings), _init_keys(settings))
    t0 = time.perf_counter()
    carry, m = run(carry, data, chunk)
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        carry, m = run(carry, data, chunk)
        jax.block_until_ready(m)
        rates.append(chunk / (time.perf_counter() - t0))
    return {
        "steps_per_s": statistics.median(rates),
        "min": min(rates),
        "max": max(rates),
        "compile_s": max(first - chunk / statistics.median(rates), 0.0),
        "batch_size": batch_size,
        "chunk": chunk,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--algos", default=",".join(algos.names()), help="comma-separated names")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--chunk", type=int, default=2000, help="updates per timed chunk")
    p.add_argument("--json", dest="json_path", help="also write the results here")
    args = p.parse_args()

    ds = synthetic_discrete(DISCRETE["obs_dim"], DISCRETE["num_actions"], DISCRETE["steps"])
    results = {}
    for name in args.algos.split(","):
        results[name] = measure(name.strip(), ds, args.batch_size, args.chunk)
        r = results[name]
        print(f"{name:8s} {r['steps_per_s']:8.0f} steps/s  (min {r['min']:.0f}, max {r['max']:.0f}, "
              f"compile {r['compile_s']:.1f} s)", flush=True)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak_mb:.0f} MB; jax {jax.__version__} on {jax.devices()[0].platform}, "
          f"obs {DISCRETE['obs_dim']}, {DISCRETE['num_actions']} actions, batch {args.batch_size}")
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
