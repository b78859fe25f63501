"""A sweep's wall time in this process against the same sweep as Ray Tune trials on a local Ray
cluster, in one run on one machine, with the parameters of every run compared bit for bit.

    .venv/bin/python benchmarks/ray_sweep.py --out benchmarks/results/ray-sweep

What a single machine can show is the overhead and the overlap: Ray starts a cluster and one
worker process per trial (each imports tether and compiles its programs), and runs as many trials
at once as the cluster has CPUs for. On a cluster of several machines the trials spread over
their CPUs the same way; that is not measured here.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

SPEC = """
datasets = ["{data}"]
steps = {steps}
seeds = {seeds}
chunk_size = 1000
checkpoint_every = {checkpoint}
diagnostics = false

[algos.cql]
hidden = [64, 64]
[algos.cql.grid]
alpha = {alphas}
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="cartpole-medium-v0")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--alphas", default="0.1,0.3,1.0,3.0")
    parser.add_argument("--cpus", type=int, default=2, help="the local cluster's CPUs (one per trial)")
    parser.add_argument("--out", type=Path, default=None, help="folder for results.json and results.md")
    args = parser.parse_args()

    import jax
    import ray

    from tether.data.registry import load_any
    from tether.engine import Run
    from tether.sweep import sweep

    load_any(args.data)  # generated once, before either timing
    work = Path(os.environ.get("TMPDIR", "/tmp")) / f"tether-ray-sweep-{os.getpid()}"
    alphas = [float(a) for a in args.alphas.split(",")]
    spec = work / "spec.toml"
    work.mkdir(parents=True)
    spec.write_text(SPEC.format(data=args.data, steps=args.steps, seeds=args.seeds,
                                checkpoint=max(1000, args.steps // 5), alphas=json.dumps(alphas)))

    t0 = time.perf_counter()
    sweep(spec, out=work / "local", progress=False)
    local_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
    started_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    sweep(spec, out=work / "ray", ray="auto", progress=False)
    ray_s = time.perf_counter() - t1
    ray.shutdown()

    same = []
    for folder in sorted((work / "local").glob("*/*")):
        a, b = Run.load(folder), Run.load(work / "ray" / folder.relative_to(work / "local"))
        same.append(all(np.array_equal(np.asarray(x), np.asarray(y))
                        for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state), strict=True)))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {
        "data": args.data, "trials": len(alphas), "steps": args.steps, "seeds": args.seeds,
        "cluster_cpus": args.cpus, "local_s": round(local_s, 1), "ray_start_s": round(started_s, 1),
        "ray_s": round(ray_s, 1), "speedup": round(local_s / (started_s + ray_s), 2),
        "identical_parameters": f"{sum(same)}/{len(same)}",
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_average": [round(x, 2) for x in os.getloadavg()], "commit": commit,
    }
    lines = [
        f"# tether sweep: in this process against Ray Tune ({args.cpus}-CPU local cluster)", "",
        f"{len(alphas)} CQL trials (α {', '.join(map(str, alphas))}) on {args.data}, {args.steps:,} updates × "
        f"{args.seeds} seeds each, 64×64; commit {commit}; {result['machine']}; load average after "
        f"{result['load_average']}.", "",
        "| path | wall time (s) |", "|---|---|",
        f"| this process, one trial after another | {local_s:.1f} |",
        f"| Ray: cluster start | {started_s:.1f} |",
        f"| Ray: the sweep ({args.cpus} trials at a time) | {ray_s:.1f} |",
        f"| speedup (this process / Ray including its start) | {result['speedup']:.2f}× |", "",
        f"Parameters identical between the two paths: {result['identical_parameters']} runs.",
    ]
    print("\n".join(lines))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(result, indent=1) + "\n")
        (args.out / "results.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
