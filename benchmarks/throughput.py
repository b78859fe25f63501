"""Training throughput of every algorithm on synthetic data, through the engine's own chunk runner.

steps/s is the median of 3 timed chunks after a compile chunk; compile time is reported apart.
The diagnostics' cost is one probe check per 1000-update chunk, as a share of the chunk's time.
Shapes follow the foundation issue: obs 8, 4 discrete actions, 256×256 MLPs, batch 256, 1 seed;
the continuous algorithms follow issue 4: obs 17, 6 action dimensions in [−1, 1] (a locomotion set).
This machine's speed varies from run to run, so each algorithm is also given as a ratio to a
reference measured in the same run: one Adam regression step of the same MLP on the same batch,
the least any update that trains one such network can cost.

Each update's floating-point work is XLA's own count for the compiled update (where the update
branches, the costlier branch), so steps/s is also a rate in GFLOP/s. It is set against the
matmul rate measured in the same run: a chain of 256×256×256 f32 matmuls, the networks' largest op.
An algorithm near 100 % of it is bound by this machine's matmul speed, not by its code. Above
both is NumPy's BLAS on a large f32 matmul (2048³, every core), a practical ceiling: a tuned
library on the shape it runs best, so an update of small matmuls running near its FLOP count at
that rate has little left to gain. The hard ceiling is the CPU's FMA peak (benchmarks/fma_peak.c).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tether import algos
from tether import diagnostics as diag
from tether.algos.core import Spec
from tether.algos.nets import MLP
from tether.atomic import atomic_write
from tether.data.dataset import Dataset
from tether.data.spaces import Box, Discrete
from tether.engine import DeviceData, Settings, chunk_runner, init_keys, init_states

DISCRETE = {"obs_dim": 8, "num_actions": 4, "steps": 100_000}
CONTINUOUS = {"obs_dim": 17, "act_dim": 6, "steps": 100_000}
ENGINE_CHUNK = 1000  # train()'s default chunk_size: the monitors run once per chunk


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


def synthetic_continuous(obs_dim: int, act_dim: int, steps: int, seed: int = 0) -> Dataset:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(steps, obs_dim)).astype(np.float32)
    term = np.zeros(steps, bool)
    term[999::1000] = True
    return Dataset.from_transitions(
        obs, rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32), rng.normal(size=steps).astype(np.float32),
        np.roll(obs, -1, axis=0), term, np.zeros(steps, bool), Box((-1.0,) * act_dim, (1.0,) * act_dim),
        origin="synthetic",
    )


def measure(name: str, ds: Dataset, batch_size: int, chunk: int, repeats: int = 3) -> dict:
    algo = algos.get(name, ds.action_space.kind)
    cfg = algo.make_config({})
    spec = Spec(ds.obs_dim, ds.action_space)
    settings = Settings(steps=chunk, seeds=1, batch_size=batch_size, chunk_size=chunk)
    run = chunk_runner(algo, cfg, spec, batch_size)
    carry = (init_states(algo, spec, cfg, settings), init_keys(settings))
    data = DeviceData.from_dataset(ds)
    result = timed(run, carry, data, chunk, repeats)
    result["update_mflop"] = update_flops(algo, cfg, spec, data, batch_size) / 1e6
    result["gflop_per_s"] = result["update_mflop"] * result["steps_per_s"] / 1e3
    states = init_states(algo, spec, cfg, settings)  # the timed carry was donated to the runner
    result["diagnostics"] = diagnostics_cost(algo, cfg, spec, ds, states, result["steps_per_s"])
    return result


def update_flops(algo, cfg, spec: Spec, data: DeviceData, batch_size: int) -> float:
    """Floating-point operations of one update of one seed, as XLA counts them in the compiled
    update (a lax.cond counts as its costlier branch)."""
    state = algo.init(jax.random.PRNGKey(0), spec, cfg)
    batch = data.sample(jax.random.PRNGKey(1), batch_size)
    compiled = jax.jit(lambda s, b: algo.step(s, b, cfg, spec)).lower(state, batch).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost  # a list of one dict in older jax
    return float(cost["flops"])


def matmul_rate(n: int = 256, length: int = 500, repeats: int = 5) -> float:
    """GFLOP/s of a chain of n×n by n×n f32 matmuls inside one jitted scan (best of `repeats`)."""
    key_a, key_w = jax.random.split(jax.random.PRNGKey(0))
    a, w = jax.random.normal(key_a, (n, n)), jax.random.normal(key_w, (n, n)) / np.sqrt(n)
    run = jax.jit(lambda a, w: jax.lax.scan(lambda x, _: (jnp.tanh(x @ w), None), a, None, length=length)[0])
    jax.block_until_ready(run(a, w))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(a, w))
        times.append(time.perf_counter() - t0)
    return 2 * n**3 * length / min(times) / 1e9


def blas_rate(n: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of NumPy's BLAS on one n×n by n×n f32 matmul (best of `repeats`, after one warm-up)."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((n, n), dtype=np.float32), rng.standard_normal((n, n), dtype=np.float32)
    a @ b
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / min(times) / 1e9


def diagnostics_cost(algo, cfg, spec: Spec, ds: Dataset, states, steps_per_s: float) -> dict:
    """What the engine's monitors add: one probe check per chunk of ENGINE_CHUNK updates (the
    default --chunk-size), as a share of that chunk's training time; the probe is built once."""
    t0 = time.perf_counter()
    monitor = diag.make_monitor(algo, cfg, spec, ds)
    build = time.perf_counter() - t0
    monitor.check(states)  # compile
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        monitor.check(states)
        times.append(time.perf_counter() - t0)
    check = statistics.median(times)
    return {"probe_build_s": build, "check_ms": 1000 * check,
            "overhead": check / (ENGINE_CHUNK / steps_per_s)}


def reference(ds: Dataset, batch_size: int, chunk: int, repeats: int = 3) -> dict:
    """Steps/s of a plain supervised step: MLP(256, 256) regression on Q-sized outputs (discrete)
    or action-sized ones (continuous), Adam."""
    out = ds.action_space.n if ds.discrete else ds.action_space.dim
    net, opt = MLP((256, 256), out), optax.adam(3e-4)

    def one(carry, data: DeviceData, length: int):
        def body(c, _):
            (params, opt_state), key = c
            key, sub = jax.random.split(key)
            b = data.sample(sub, batch_size)

            def loss(p):
                return jnp.mean((net.apply(p, b.observations) - b.rewards[:, None]) ** 2)

            value, grads = jax.value_and_grad(loss)(params)
            updates, opt_state = opt.update(grads, opt_state, params)
            return ((optax.apply_updates(params, updates), opt_state), key), {"loss": value}

        carry, ms = jax.lax.scan(body, carry, None, length=length)
        return carry, jax.tree.map(jnp.mean, ms)

    run = jax.jit(one, static_argnums=2)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, ds.obs_dim)))
    carry = ((params, opt.init(params)), jax.random.PRNGKey(1))
    return timed(run, carry, DeviceData.from_dataset(ds), chunk, repeats)


def timed(run, carry, data: DeviceData, chunk: int, repeats: int) -> dict:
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
        "chunk": chunk,
    }


def run_set(ds: Dataset, names: list[str], args) -> dict:
    """The reference and each algorithm on one dataset, in this order, printed as they finish."""
    ref = reference(ds, args.batch_size, args.chunk)
    matmul, blas = matmul_rate(), blas_rate()
    print(f"{'reference':10s} {ref['steps_per_s']:6.0f} steps/s  (one Adam step of the same MLP); "
          f"256×256×256 f32 matmul {matmul:.0f} GFLOP/s; NumPy BLAS 2048³ f32 {blas:.0f} GFLOP/s")
    results = {"reference": ref, "matmul_gflop_per_s": matmul, "blas_gflop_per_s": blas}
    for name in names:
        r = results[name] = measure(name, ds, args.batch_size, args.chunk)
        r["ratio_to_reference"] = r["steps_per_s"] / ref["steps_per_s"]
        r["share_of_matmul_rate"] = r["gflop_per_s"] / matmul
        r["blas_bound_steps_per_s"] = blas * 1e3 / r["update_mflop"]  # FLOP count at the BLAS rate
        d = r["diagnostics"]
        print(f"{name:10s} {r['steps_per_s']:6.0f} steps/s  ({r['ratio_to_reference']:.2f}× reference; "
              f"min {r['min']:.0f}, max {r['max']:.0f}, compile {r['compile_s']:.1f} s); "
              f"{r['update_mflop']:.0f} MFLOP per update = {r['gflop_per_s']:.0f} GFLOP/s "
              f"({100 * r['share_of_matmul_rate']:.0f} % of the matmul rate; at the BLAS rate "
              f"{r['blas_bound_steps_per_s']:.0f} steps/s); diagnostics "
              f"{d['check_ms']:.1f} ms per {ENGINE_CHUNK}-update chunk = {100 * d['overhead']:.2f}% "
              f"(probe built once in {d['probe_build_s']:.1f} s)", flush=True)
    return results


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--algos", default=",".join(algos.names()), help="comma-separated names (discrete)")
    p.add_argument("--continuous", default=",".join(algos.names("continuous")),
                   help="comma-separated continuous names, on obs 17 / act 6 data ('' for none)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--chunk", type=int, default=2000, help="updates per timed chunk")
    p.add_argument("--json", dest="json_path", help="also write the results here")
    args = p.parse_args()

    ds = synthetic_discrete(DISCRETE["obs_dim"], DISCRETE["num_actions"], DISCRETE["steps"])
    results = run_set(ds, [n.strip() for n in args.algos.split(",") if n.strip()], args)
    names = [n.strip() for n in args.continuous.split(",") if n.strip()]
    if names:
        print(f"continuous: obs {CONTINUOUS['obs_dim']}, act {CONTINUOUS['act_dim']}")
        ds = synthetic_continuous(CONTINUOUS["obs_dim"], CONTINUOUS["act_dim"], CONTINUOUS["steps"])
        results["continuous"] = run_set(ds, names, args)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    results["peak_rss_mb"] = peak_mb
    print(f"peak RSS {peak_mb:.0f} MB; jax {jax.__version__} on {jax.devices()[0].platform}, "
          f"obs {DISCRETE['obs_dim']}, {DISCRETE['num_actions']} actions, batch {args.batch_size}")
    if args.json_path:
        atomic_write(args.json_path, json.dumps(results, indent=2).encode())


if __name__ == "__main__":
    main()
