"""Where a training process's memory goes: resident memory after each stage of `tether train`'s
path on one dataset, in a fresh process per measurement, with the heavy modules each stage
imported, the peak, the training speed, and the XLA compilations with the highest RSS while
each ran (sampled every 5 ms).

    .venv/bin/python benchmarks/memory.py --out benchmarks/results/memory
    .venv/bin/python benchmarks/memory.py --dataset hopper-medium-replay-v0 --algo iql

Stages (cumulative, RSS from /proc/self/statm): the interpreter; `import tether` and the engine;
the dataset loaded (Parquet → Arrow → NumPy); the training run's first chunk (device copy of the
data, the XLA programs compiled, the optimiser states); the end of --updates updates; the same
after glibc's malloc_trim(0), which hands back freed heap the allocator kept (what is left is
live). The peak is VmHWM at the end (peers_d3rlpy.peak_rss_mb). By default the dataset is a
generated one like the design's reference: 1 000 000 steps of 17-dim float32 observations and
6-dim actions in 1 000 episodes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

HEAVY = ("matplotlib", "gymnasium", "mujoco", "onnx", "onnxruntime", "scipy", "pandas", "ray", "psycopg",
         "minari", "h5py", "rich", "pyarrow", "flax", "optax", "jax", "click", "PIL")

WORKER = r"""
import ctypes, json, logging, os, sys, threading, time
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
samples = []  # (time, RSS) every 5 ms: where between two events the peak fell
def sample():
    while True:
        samples.append((time.perf_counter(), rss()))
        time.sleep(0.005)
threading.Thread(target=sample, daemon=True).start()
compiles = []  # each XLA compilation: its program, seconds, RSS before, highest RSS while it ran
class Compiles(logging.Handler):
    def emit(self, record):
        text = record.getMessage()
        if text.startswith("Compiling "):
            compiles.append({{"program": text.split()[1], "start": time.perf_counter(), "rss_before_mb": round(rss(), 1)}})
        elif text.startswith("Finished XLA compilation") and compiles:
            c = compiles[-1]
            c["seconds"] = round(time.perf_counter() - c["start"], 2)
            c["peak_during_mb"] = round(max([r for t, r in samples if t >= c["start"]] + [rss()]), 1)
heavy = {heavy!r}
def loaded():
    return sorted(m for m in heavy if m in sys.modules)
out = {{"stages": []}}
def stage(name):
    out["stages"].append({{"stage": name, "rss_mb": round(rss(), 1), "modules": loaded()}})
stage("interpreter")
import tether
from tether.engine import train
stage("import tether, tether.engine")
import jax
jax.config.update("jax_log_compiles", True)
logging.getLogger("jax").addHandler(Compiles())
logging.getLogger("jax").propagate = False  # the log lines are data here, not output
ds = tether.load({data!r})
stage("dataset loaded")
times = []
class Timer:
    def __init__(self, *a, **k): pass
    def __enter__(self):
        def advance(n): times.append(time.perf_counter())
        return advance
    def __exit__(self, *a): return False
import tether.engine.run as run_module
run_module.progress_bar = Timer
first = {{}}
def on_chunk(step, lines, written):
    if not first:
        first["rss"] = rss()
run = train(ds, {algo!r}, {{"hidden": (256, 256)}}, steps={updates}, seeds=1, batch_size=256,
            chunk_size={chunk}, diagnostics=False, progress=True, on_chunk=on_chunk,
            keep_programs=False)  # as `tether train` runs it
out["stages"].append({{"stage": "first chunk trained (device data, compiled programs)",
                       "rss_mb": round(first["rss"], 1), "modules": loaded()}})
stage("end of training")
sys.path.insert(0, {here!r})
from peers_d3rlpy import peak_rss_mb  # VmHWM, not ru_maxrss, which execve keeps from the parent
out["peak_rss_mb"] = round(peak_rss_mb(), 1)
ctypes.CDLL("libc.so.6").malloc_trim(0)  # freed heap the allocator kept, handed back
stage("end of training, after malloc_trim")
out["compiles"] = [{{k: v for k, v in c.items() if k != "start"}} for c in compiles if "seconds" in c]
gaps = [b - a for a, b in zip(times, times[1:])]
out["steps_per_s"] = round({chunk} / sorted(gaps)[len(gaps) // 2], 1) if gaps else None
out["dataset"] = {{"steps": int(ds.num_steps), "obs_dim": int(ds.obs_dim),
                   "observation_mb": round(ds.observations.nbytes / 2**20, 1)}}
print(json.dumps(out))
"""


def synthetic(path: Path, steps: int, obs_dim: int, act_dim: int, episode: int = 1000) -> Path:
    """A continuous dataset of `steps` steps in episodes of `episode` (the last cut by a timeout)."""
    if path.exists():
        return path
    import numpy as np

    from tether.data import Box, Dataset

    rng = np.random.default_rng(0)
    obs = rng.standard_normal((steps, obs_dim), dtype=np.float32)
    nxt = np.roll(obs, -1, axis=0)
    ends = np.zeros(steps, bool)
    ends[episode - 1::episode] = True
    ds = Dataset.from_transitions(obs, rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32),
                                  rng.standard_normal(steps).astype(np.float32), nxt, np.zeros(steps, bool),
                                  ends, Box([-1.0] * act_dim, [1.0] * act_dim), metadata={"gamma": 0.99},
                                  origin=path.name)
    ds.save(path)
    return path


def measure(data: str, algo: str, updates: int, chunk: int) -> dict:
    code = WORKER.format(heavy=HEAVY, data=data, algo=algo, updates=updates, chunk=chunk,
                         here=str(Path(__file__).resolve().parent))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def table(result: dict, label: str) -> list[str]:
    lines = [f"### {label}", "", "| stage | RSS (MB) | added (MB) | heavy modules imported by then |",
             "|---|---|---|---|"]
    before = 0.0
    for s in result["stages"]:
        lines.append(f"| {s['stage']} | {s['rss_mb']:.0f} | {s['rss_mb'] - before:+.0f} | "
                     f"{', '.join(s['modules']) or '—'} |")
        before = s["rss_mb"]
    heavy = sorted(result.get("compiles", []), key=lambda c: -c["seconds"])[:3]
    if heavy:
        lines += ["", "| XLA compilation (the longest) | seconds | RSS before (MB) | highest RSS while it ran (MB) |",
                  "|---|---|---|---|"]
        lines += [f"| {c['program']} | {c['seconds']:.1f} | {c['rss_before_mb']:.0f} | {c['peak_during_mb']:.0f} |"
                  for c in heavy]
    d = result["dataset"]
    lines += ["", f"Peak RSS {result['peak_rss_mb']:.0f} MB; {result['steps_per_s']} steps/s (median chunk); "
              f"the dataset: {d['steps']:,} steps, {d['obs_dim']}-dim observations "
              f"({d['observation_mb']:.0f} MB of float32 observations).", ""]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=None, help="a file or name (default: the generated 1M-step set)")
    parser.add_argument("--algo", default="iql")
    parser.add_argument("--updates", type=int, default=3000)
    parser.add_argument("--chunk", type=int, default=500)
    parser.add_argument("--label", default="this tree")
    parser.add_argument("--out", type=Path, default=None, help="folder for results.json and results.md")
    args = parser.parse_args()
    data = args.dataset or str(synthetic(Path(tempfile.gettempdir()) / "tether-memory-1m-17.parquet",
                                         1_000_000, 17, 6))
    result = measure(data, args.algo, args.updates, args.chunk)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()
    result.update(data=args.dataset or "generated: 1M steps, 17-dim observations, 6-dim actions",
                  algo=args.algo, updates=args.updates, commit=commit, label=args.label,
                  machine=f"{platform.machine()}, {os.cpu_count()} cores",
                  load_average=[round(x, 2) for x in os.getloadavg()])
    lines = table(result, f"{args.label} ({commit}): {args.algo}, 256×256, batch 256, {args.updates:,} updates")
    print("\n".join(lines))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        runs = json.loads((args.out / "results.json").read_text()) if (args.out / "results.json").exists() else []
        runs.append(result)
        (args.out / "results.json").write_text(json.dumps(runs, indent=1) + "\n")
        with open(args.out / "results.md", "a") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
