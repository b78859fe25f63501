"""Off-policy estimates against true values on the discrete benchmark datasets.

For each dataset, four policies are evaluated from the data alone and then rolled out for their
true discounted value: the scripted expert mixed ε-greedy with ε = 0.1 and ε = 0.5 (stochastic,
every action possible), and the greedy policies of `bc` and `cql` trained on that dataset (one
seed each, `--train-steps` updates, MLP 64×64). Every estimator of `tether.ope` runs with the
dataset's logged behaviour probabilities; FQE (the model of DR and WDR) trains `--fqe-steps`
updates per policy on the engine, all four policies vmapped. True values: `--episodes` rollouts
per policy from environment seeds 1,000,000 on, discounted with the dataset's γ (0.99), the
same time limit (500) as the data. Writes OUT.json after every dataset and OUT.md at the end.

    python benchmarks/ope.py --out benchmarks/results/ope
    python benchmarks/ope.py --datasets cartpole-mixed-v0 --out /tmp/ope-mixed
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import tether
from scores import machine  # benchmarks/ is the script's folder: one definition of the machine line
from tether.atomic import atomic_write
from tether.engine import train
from tether.envs import suite
from tether.ope import FunctionPolicy, evaluate, run_policies
from tether.ope.evaluate import METHODS
from tether.ope.selection import compare, rollout_values

EVAL_SEED = 1_000_000
TOLERANCE = 0.10  # the target: FQE within 10 % of the true value




def expert_policy(env, eps: float) -> FunctionPolicy:
    def probs(obs):
        p = np.full((len(obs), env.n_actions), eps / env.n_actions)
        p[np.arange(len(obs)), env.expert(obs)] += 1.0 - eps
        return p

    return FunctionPolicy(probs, env.n_actions, f"expert ε={eps:g}")


def run_one(name: str, args) -> dict:
    t0 = time.perf_counter()
    ds = tether.load(name)
    env = suite.get(name).env
    policies = [expert_policy(env, 0.1), expert_policy(env, 0.5)]
    for algo in ("bc", "cql"):
        run = train(ds, algo, {"hidden": (64, 64)}, steps=args.train_steps, seeds=1, seed=0,
                    chunk_size=1000, progress=False)
        policies += run_policies(run, dataset=ds)
    names = ["expert ε=0.1", "expert ε=0.5", "bc greedy", "cql greedy"]
    t1 = time.perf_counter()
    ev = evaluate(policies, ds, "all", names=names, behavior="logged", bootstrap=args.bootstrap,
                  fqe_steps=args.fqe_steps, fqe_config={"hidden": (64, 64)}, seed=0)
    t2 = time.perf_counter()
    truth = rollout_values(policies, env.env_id, episodes=args.episodes, gamma=ev.gamma, seed=EVAL_SEED)
    rows = []
    for name_p, pr, tr in zip(names, ev.policies, truth, strict=True):
        row = {"policy": name_p, "true": tr["discounted"], "true_std": tr["discounted_std"],
               "true_return": tr["return"], "overlap": pr.overlap, "estimates": {}}
        for m, e in pr.estimates.items():
            row["estimates"][m] = {"value": e.value, "lower": e.lower, "upper": e.upper,
                                   "unsupported": e.unsupported,
                                   "rel_error": None if e.value is None else (e.value - tr["discounted"]) / abs(tr["discounted"])}
        rows.append(row)
    selection = {m: compare(names, [r["estimates"][m]["value"] for r in rows], [r["true"] for r in rows], k=2)
                 for m in METHODS if m != "model"}
    return {"dataset": name, "episodes": ds.num_episodes, "steps": ds.num_steps,
            "behavior_value": ev.behavior.value, "rows": rows, "selection": selection,
            "seconds": {"train": t1 - t0, "ope": t2 - t1, "rollouts": time.perf_counter() - t2},
            "fqe_final_metrics": [pr.estimates["fqe"].details.get("final_metrics")
                                  if pr.estimates["fqe"].supported else None for pr in ev.policies]}


def cell(est: dict, flagged: bool = False) -> str:
    if est["value"] is None:
        return "unsup."
    return f"{est['value']:.1f} ({100 * est['rel_error']:+.0f}%){'†' if flagged else ''}"


def off_support(row: dict) -> bool:
    o = row["overlap"]
    return bool(o.get("checked")) and o["unsupported_mass"] > 0.01


def markdown(doc: dict) -> str:
    s = doc["settings"]
    methods = ["fqe", "wdr", "dr", "wis", "cwpdis", "pdis", "is"]
    lines = [
        f"Off-policy estimates of four policies per dataset against their true discounted value "
        f"(γ = 0.99; mean of {s['episodes']} rollouts from env seeds {EVAL_SEED:,}); relative error in "
        f"parentheses, `unsup.` where the estimator refuses (no overlap, weights overflowing, or the "
        f"policy acting where the behaviour never did). FQE: {s['fqe_steps']:,} updates, MLP 64×64, "
        f"target copied every 50 updates; bc and cql: {s['train_steps']:,} updates, one seed, greedy. "
        f"Behaviour probabilities: logged. {s['bootstrap']} bootstrap resamples. jax {doc['jax']} on a "
        f"{doc['machine']}; total {doc['minutes']:.1f} min.",
        "",
        "| dataset | policy | true | " + " | ".join(methods) + " |",
        "|---|---|---|" + "---|" * len(methods),
    ]
    hits = total = 0
    for r in doc["results"]:
        for row in r["rows"]:
            fqe = row["estimates"]["fqe"]
            if fqe["rel_error"] is not None:
                total += 1
                hits += abs(fqe["rel_error"]) <= TOLERANCE
            lines.append(f"| `{r['dataset']}` | {row['policy']} | {row['true']:.1f} | "
                         + " | ".join(cell(row["estimates"][m], off_support(row)) for m in methods) + " |")
    pairs = sum(len(r["rows"]) for r in doc["results"])
    lines += ["", "† the policy puts more than 1% of its choices on actions the behaviour (by the BC "
              "model) takes with probability below 0.001: the IS family still answers, with a warning; "
              "FQE, DR and WDR refuse.", "",
              f"FQE within {100 * TOLERANCE:g}% of the true value in {hits} of {total} supported "
              f"policy–dataset pairs ({pairs - total} refused). Within {100 * TOLERANCE:g}%, by method "
              "(supported pairs):", ""]
    counts = []
    for m in methods:
        errs = [row["estimates"][m]["rel_error"] for r in doc["results"] for row in r["rows"]]
        ok = [e for e in errs if e is not None]
        counts.append(f"{m} {sum(abs(e) <= TOLERANCE for e in ok)}/{len(ok)}")
    lines += ["- " + ", ".join(counts), ""]
    lines += ["Selection over each dataset's four policies (Spearman ρ between estimate and true value; "
              "regret@1 = true best − true value of the estimator's pick):", "",
              "| dataset | " + " | ".join(f"{m} ρ / regret@1" for m in ("fqe", "wdr", "wis")) + " |",
              "|---|---|---|---|"]
    for r in doc["results"]:
        cells = []
        for m in ("fqe", "wdr", "wis"):
            v = r["selection"][m]
            rho = "—" if v["spearman"] is None else f"{v['spearman']:.2f}"
            cells.append(f"{rho} / {v['regret@1']:.1f}")
        lines.append(f"| `{r['dataset']}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", default=",".join(suite.names()))
    ap.add_argument("--out", default="benchmarks/results/ope")
    ap.add_argument("--fqe-steps", type=int, default=20_000)
    ap.add_argument("--train-steps", type=int, default=5_000)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--bootstrap", type=int, default=200)
    ap.add_argument("--markdown", metavar="JSON", help="Only rewrite OUT.md from a finished OUT.json.")
    args = ap.parse_args()
    if args.markdown:
        doc = json.loads(Path(args.markdown).read_text())
        atomic_write(Path(args.out + ".md"), markdown(doc).encode())
        print(markdown(doc))
        return
    import jax

    start = time.perf_counter()
    doc = {"settings": {k: getattr(args, k) for k in ("fqe_steps", "train_steps", "episodes", "bootstrap")},
           "jax": jax.__version__, "machine": machine(), "results": []}
    for name in args.datasets.split(","):
        r = run_one(name, args)
        doc["results"].append(r)
        doc["minutes"] = (time.perf_counter() - start) / 60
        atomic_write(Path(args.out + ".json"), json.dumps(doc, indent=2).encode())
        fqe = [f"{row['policy']}: {row['estimates']['fqe']['value']} vs {row['true']:.2f}" for row in r["rows"]]
        print(f"{name} ({r['seconds']['ope']:.0f} s OPE): " + "; ".join(fqe), flush=True)
    atomic_write(Path(args.out + ".md"), markdown(doc).encode())
    print(markdown(doc))


if __name__ == "__main__":
    main()
