"""Latency of an exported policy against the JAX one: the NumPy loader, onnxruntime and the run's
own jitted act, per call, at batch 1 (one decision at a time, as a deployed policy acts) and 1024.

Shapes as benchmarks/throughput.py: obs 8, 4 discrete actions, 256×256 MLPs, one seed, as
initialised (latency does not depend on training). Median of 200 calls (20 at batch 1024)
after 5 warm-up calls; onnxruntime on one thread, as the export's own check runs it. On a
machine shared with other jobs, NumPy's multi-threaded BLAS slowed several-fold at batch 1024
here; OPENBLAS_NUM_THREADS=1 gives steadier numbers.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tether import algos
from tether.algos.core import Spec
from tether.data.spaces import Discrete
from tether.engine import Run, Settings
from tether.export import _onnx_runner, export
from tether.export_loader import Policy


def median_seconds(fn, obs, calls: int) -> float:
    for _ in range(5):
        fn(obs)
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        fn(obs)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def measure(name: str, folder: Path) -> list[dict]:
    algo = algos.get(name)
    cfg, spec = algo.make_config({}), Spec(8, Discrete(4))
    state = jax.tree.map(lambda x: jnp.asarray(x)[None], algo.init(jax.random.PRNGKey(0), spec, cfg))
    run = Run(algo, cfg, spec, Settings(steps=1), state, step=0)
    npz, onnx_file = folder / f"{name}.npz", folder / f"{name}.onnx"
    export(run, npz, "numpy")
    export(run, onnx_file, "onnx")
    runners = {
        "jax (Run.act)": lambda o: np.asarray(run.act(o)),
        "numpy loader": Policy(npz),
        "onnxruntime": _onnx_runner(onnx_file.read_bytes()),
    }
    rows = []
    for batch, calls in ((1, 200), (1024, 20)):
        obs = np.random.default_rng(0).normal(size=(batch, 8)).astype(np.float32)
        for runner, fn in runners.items():
            s = median_seconds(fn, obs, calls)
            rows.append({"algo": name, "runtime": runner, "batch": batch, "us_per_call": s * 1e6})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", default="dqn,bcq", help="comma-separated algorithm names")
    parser.add_argument("--json", help="also write the rows here")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.algos.split(","):
            rows.extend(measure(name, Path(tmp)))
    print("| algo | runtime | batch | µs per call |\n|---|---|---|---|")
    for r in rows:
        print(f"| `{r['algo']}` | {r['runtime']} | {r['batch']} | {r['us_per_call']:.0f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
