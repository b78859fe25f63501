"""Returns of the algorithms on the benchmark datasets: mean ± std over seeds.

`--kind discrete` (the default) runs the discrete algorithms on the CartPole and Acrobot sets;
`--kind continuous` runs the continuous ones on the locomotion sets (Hopper, HalfCheetah,
Walker2d; Pendulum's small sets by name).

For each dataset × algorithm: `tether.engine.train` in memory (no run folder), the same MLP for
every algorithm (`hidden`, so only the algorithm differs), then `tether.rollouts.evaluate` of every
seed's evaluation policy (greedy, or the deterministic mode) from environment seeds 1,000,000 on (states the datasets' episodes did not
start from). Each seed's return is its mean over the evaluation episodes; the table gives the mean
± std of those over seeds, and the normalized score 100·(R − random)/(expert − random) from the
registry's reference returns. Writes OUT.json and OUT.md (atomically; the JSON after every
dataset, so an interrupted run keeps what it finished). `--merge` joins several JSON results (runs
done dataset by dataset) into one table without training. `--set ALGO.KEY=VALUE` changes one
algorithm's option (repeatable); that algorithm's column is then labelled with its changes, e.g.
`rebrac (actor_bc_coef=0.01)`, so a merged table never mixes two configurations in one column.

    python benchmarks/scores.py --datasets cartpole-mixed-v0,acrobot-mixed-v0 --out benchmarks/results/mixed
    python benchmarks/scores.py --merge benchmarks/results/mixed.json benchmarks/results/rest.json
    python benchmarks/scores.py --kind continuous --datasets hopper-medium-replay-v0 --steps 50000 \\
        --seeds 3 --out benchmarks/results/locomotion-hopper
    python benchmarks/scores.py --kind continuous --algos rebrac --set rebrac.actor_bc_coef=0.01 \\
        --datasets walker2d-medium-expert-v0 --out benchmarks/results/rebrac-walker-beta
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from tether.atomic import atomic_write
from tether.data.spaces import Discrete
from tether.envs import suite

ALGOS = {"discrete": ("dqn", "bc", "bcq", "cql", "iql"),
         "continuous": ("td3", "bc", "td3bc", "iql", "cql", "rebrac")}
HIDDEN = {"discrete": "64,64", "continuous": "256,256"}
EVAL_SEED = 1_000_000
# settings that must agree for results to share one table
COMPARABLE = ("kind", "steps", "seeds", "hidden", "batch_size", "chunk_size", "eval_episodes",
              "eval_seed")


def fail(message: str) -> None:
    """Bad input: one line on stderr, exit code 2 (as argparse's own errors)."""
    print(f"{Path(sys.argv[0]).name}: error: {message}", file=sys.stderr)  # scores.py or peers.py
    sys.exit(2)


def names_of(kind: str) -> list[str]:
    """The registered datasets of an action kind (continuous: the locomotion sets, without
    Pendulum's small test sets)."""
    from tether.envs.continuous import CONTROL

    continuous = {e.env_id for k, e in CONTROL.items() if k != "pendulum"}
    if kind == "discrete":
        return [n for n, e in suite.REGISTRY.items() if e.env in suite.ENVS.values()]
    return [n for n, e in suite.REGISTRY.items() if e.env.env_id in continuous]


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()}-core CPU ({model})"


def behavior(name: str) -> dict:
    e = suite.get(name)
    return {
        "mean": e.return_mean,
        "std": e.return_std,
        "episodes": e.episodes,
        "normalized": float(e.env.normalized_score(e.return_mean)),
    }


def parse_sets(items: list[str], algos: list[str]) -> dict[str, dict[str, str]]:
    """`ALGO.KEY=VALUE` items as {algo: {key: value}}; the values stay strings (the algorithm's
    make_config types them, and refuses unknown keys by name)."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        head, eq, value = item.partition("=")
        algo, dot, key = head.partition(".")
        if not eq or not dot or not key:
            fail(f"--set expects ALGO.KEY=VALUE, got {item!r}")
        if algo not in algos:
            fail(f"--set {item!r} names {algo!r}, which is not in --algos")
        out.setdefault(algo, {})[key] = value
    return out


def label(algo: str, overrides: dict[str, str]) -> str:
    """The column of an algorithm: its name, and its changed options if any."""
    if not overrides:
        return algo
    return f"{algo} ({', '.join(f'{k}={v}' for k, v in overrides.items())})"


def run_one(ds, name: str, algo: str, overrides: dict[str, str], args) -> dict:
    from tether.engine import train
    from tether.rollouts import evaluate

    entry = suite.get(name)
    t0 = time.perf_counter()
    config = {"hidden": tuple(args.hidden), **overrides}
    run = train(ds, algo, config, steps=args.steps, seeds=args.seeds,
                batch_size=args.batch_size, chunk_size=args.chunk_size, progress=False)
    train_s = time.perf_counter() - t0
    ev = evaluate(run, entry.env.env_id, episodes=args.eval_episodes, seed=EVAL_SEED)
    wall = time.perf_counter() - t0
    returns = [float(r) for r in ev.mean]
    out = {
        "returns": returns,  # per seed: mean over the evaluation episodes
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "normalized": [float(x) for x in entry.env.normalized_score(returns)],
        "seeds": run.seeds,
        "algo": algo,
        "overrides": overrides,
    }
    out["normalized_mean"] = float(np.mean(out["normalized"]))
    out["normalized_std"] = float(np.std(out["normalized"]))
    last = {s: [m for m in run.metrics if m["seed"] == s and "loss" in m][-1] for s in run.seeds}
    for key in ("q_data", "q_ood"):
        if all(key in m for m in last.values()):
            vals = [float(last[s][key]) for s in run.seeds]
            out[f"final_{key}"] = vals
            out[f"final_{key}_mean"] = float(np.mean(vals))
    out["train_s"] = train_s
    out["wall_s"] = wall
    return out


def fmt(x: float) -> str:
    return f"{x:.1f}"


def score(x: float) -> str:
    """A normalized score to the nearest integer, never "-0"."""
    text = f"{x:.0f}"
    return "0" if text == "-0" else text


def markdown(doc: dict) -> str:
    s = doc["settings"]
    algos = s["algos"]
    hidden = "×".join(str(h) for h in s["hidden"])
    minutes = s["wall_s"] / 60
    lines = [
        f"Mean ± std over {s['seeds']} seeds of the evaluation return (each seed: mean of "
        f"{s['eval_episodes']} episodes of its greedy or deterministic policy, env seeds from {s['eval_seed']:,}); "
        f"normalized score 100·(R − random)/(expert − random) in parentheses. "
        f"{s['steps']:,} updates per seed, batch {s['batch_size']}, the same MLP {hidden} for every "
        f"algorithm, otherwise each algorithm's default config; jax {s['jax']} on a {s['machine']}; "
        f"total wall time {minutes:.1f} min. Best algorithm per row in bold (ties all bold); behaviour is the "
        f"dataset's own return (mean ± std over its episodes).",
        "",
        "| dataset | behaviour | " + " | ".join(algos) + " |",
        "|---|---|" + "---|" * len(algos),
    ]
    for name, res in doc["results"].items():
        b = res["behavior_return"]
        row = [f"`{name}`", f"{fmt(b['mean'])} ± {fmt(b['std'])} ({score(b['normalized'])})"]
        present = {a: res["algos"][a] for a in algos if a in res["algos"]}
        top = max((r["return_mean"] for r in present.values()), default=None)
        for a in algos:
            if a not in present:
                row.append("—")
                continue
            r = present[a]
            cell = f"{fmt(r['return_mean'])} ± {fmt(r['return_std'])} ({score(r['normalized_mean'])})"
            row.append(f"**{cell}**" if r["return_mean"] == top else cell)  # ties all bold
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def write(doc: dict, out: str) -> None:
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out_path.with_name(out_path.name + ".json"), json.dumps(doc, indent=2).encode())
    atomic_write(out_path.with_name(out_path.name + ".md"), markdown(doc).encode())


def renormalize(name: str, res: dict) -> None:
    """Behaviour and normalized scores from the registry as it is now: a part run before its
    set's reference returns were recorded has NaN there; the measured returns are kept as they are."""
    res["behavior_return"] = behavior(name)
    ref = suite.reference(res["env_id"])
    res["reference_returns"] = {"random": ref[0], "expert": ref[1]}
    for r in res["algos"].values():
        r["normalized"] = [float(x) for x in suite.normalized_score(res["env_id"], r["returns"])]
        r["normalized_mean"] = float(np.mean(r["normalized"]))
        r["normalized_std"] = float(np.std(r["normalized"]))


def merge(files: list[str], out: str) -> dict:
    docs = [json.loads(Path(f).read_text()) for f in files]
    first = docs[0]["settings"]
    for f, d in zip(files[1:], docs[1:], strict=True):
        diff = [k for k in COMPARABLE if d["settings"].get(k, "discrete" if k == "kind" else None)
                != first.get(k, "discrete" if k == "kind" else None)]
        if diff:
            fail(f"{f} differs from {files[0]} in {', '.join(diff)}; "
                 f"results with different settings do not share a table")
    results = {}
    for d in docs:
        results.update(d["results"])
    for name, res in results.items():
        renormalize(name, res)
    order = {n: i for i, n in enumerate(suite.names())}
    results = dict(sorted(results.items(), key=lambda kv: order.get(kv[0], len(order))))
    algos = list(dict.fromkeys(a for d in docs for a in d["settings"]["algos"]))
    settings = {**first, "algos": algos, "wall_s": sum(d["settings"]["wall_s"] for d in docs),
                "datasets": list(results), "merged_from": [str(f) for f in files]}
    doc = {"settings": settings, "results": results}
    write(doc, out)
    return doc


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--kind", choices=("discrete", "continuous"), default="discrete")
    p.add_argument("--algos", help="comma-separated algorithm names (default: the kind's: "
                   + "; ".join(f"{k}: {','.join(v)}" for k, v in ALGOS.items()) + ")")
    p.add_argument("--datasets", help="comma-separated dataset names (default: every set of the kind)")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--steps", type=int, default=10_000, help="updates per seed")
    p.add_argument("--hidden", help="the MLP of every algorithm (default: "
                   + "; ".join(f"{k}: {v}" for k, v in HIDDEN.items()) + ")")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--chunk-size", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--out", default="benchmarks/results/scores", help="writes OUT.json and OUT.md")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="ALGO.KEY=VALUE",
                   help="one algorithm option, e.g. --set rebrac.actor_bc_coef=0.01 (repeatable)")
    p.add_argument("--merge", nargs="+", metavar="FILE",
                   help="merge these JSON results into one table (no training)")
    args = p.parse_args()

    if args.merge:
        doc = merge(args.merge, args.out)
        print(markdown(doc), end="")
        print(f"wrote {args.out}.json and {args.out}.md", flush=True)
        return

    import jax

    from tether import algos as registry

    args.hidden = [int(h) for h in (args.hidden or HIDDEN[args.kind]).split(",") if h.strip()]
    algo_names = [a.strip() for a in (args.algos or ",".join(ALGOS[args.kind])).split(",") if a.strip()]
    datasets = [d.strip() for d in (args.datasets or ",".join(names_of(args.kind))).split(",") if d.strip()]
    sets = parse_sets(args.sets, algo_names)
    from tether.errors import ConfigError

    for a in algo_names:
        algo = registry.get(a, args.kind)  # unknown names and options fail here, before any training
        try:
            algo.make_config(sets.get(a))
        except ConfigError as e:
            fail(f"--set: {e}")
    labels = {a: label(a, sets.get(a, {})) for a in algo_names}
    for d in datasets:
        suite.get(d)
    settings = {
        "kind": args.kind, "algos": list(labels.values()), "datasets": datasets, "steps": args.steps, "seeds": args.seeds,
        "hidden": args.hidden, "batch_size": args.batch_size, "chunk_size": args.chunk_size,
        "eval_episodes": args.eval_episodes, "eval_seed": EVAL_SEED, "jax": jax.__version__,
        "platform": jax.devices()[0].platform, "machine": machine(), "wall_s": 0.0,
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    doc = {"settings": settings, "results": {}}
    t_start = time.perf_counter()
    print(f"{len(datasets)} datasets × {len(algo_names)} algorithms × {args.seeds} seeds, "
          f"{args.steps} updates each, MLP {args.hidden}; jax {jax.__version__} on {machine()}",
          flush=True)
    for name in datasets:
        t0 = time.perf_counter()
        ds = suite.load_named(name)
        if isinstance(ds.action_space, Discrete) != (args.kind == "discrete"):
            print(f"{name}: skipped, its actions are not {args.kind}", flush=True)
            continue
        b = behavior(name)
        entry = {"behavior_return": b, "env_id": suite.get(name).env.env_id,
                 "reference_returns": {"random": suite.get(name).env.random_return,
                                       "expert": suite.get(name).env.expert_return},
                 "algos": {}}
        doc["results"][name] = entry
        print(f"{name}: behaviour {b['mean']:.1f} ± {b['std']:.1f} ({score(b['normalized'])})",
              flush=True)
        for algo in algo_names:
            r = entry["algos"][labels[algo]] = run_one(ds, name, algo, sets.get(algo, {}), args)
            q = ""
            if "final_q_data_mean" in r:
                q = f"  q_data {r['final_q_data_mean']:.3g}, q_ood {r['final_q_ood_mean']:.3g}"
            print(f"  {name} {labels[algo]:4s} {r['return_mean']:8.1f} ± {r['return_std']:6.1f} "
                  f"({r['normalized_mean']:5.1f}){q}  {r['wall_s']:.0f} s", flush=True)
        entry["wall_s"] = time.perf_counter() - t0
        settings["wall_s"] = time.perf_counter() - t_start
        write(doc, args.out)  # after every dataset: an interrupted run keeps what it did
        print(f"{name}: done in {entry['wall_s']:.0f} s (total {settings['wall_s']:.0f} s)", flush=True)
    settings["wall_s"] = time.perf_counter() - t_start
    settings["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    write(doc, args.out)
    print(markdown(doc), end="")
    print(f"wrote {args.out}.json and {args.out}.md", flush=True)


if __name__ == "__main__":
    main()
