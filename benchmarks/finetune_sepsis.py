"""`tether finetune` on ICU-Sepsis: from a fit of the clinicians' log, K stages of P simulated
patients each, against the exact values.

For each log seed (drawn as benchmarks/fit_sepsis.py draws them): `tether.fit` with the budget's
count-based SPIBB grid only (its trained candidates, BC included, are left out to save their
training time: on the log seeds measured in benchmarks/results/fit-sepsis-paired a SPIBB table
always won), then `tether.finetune` in the ICU-Sepsis environment, with the same budget from
scratch beside it. Reports the true survival of every policy each stage deployed, the stages
that deployed one below the clinicians' (target 0), the final policy's true value against the
optimal 0.875, the rollbacks, the dip and the regrets. Writes JSON and markdown:

    .venv/bin/python benchmarks/finetune_sepsis.py --seeds 5 --stages 5 --patients 2000 \
        --out benchmarks/results/finetune-sepsis
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from fit_sepsis import log, record
from tether.atomic import atomic_write


def one(seed: int, budget: str, stages: int, patients: int, blocks: int) -> dict:
    from tether import pipeline
    from tether.envs import sepsis
    from tether.finetune import finetune

    ds = log("clinicians", seed, None)
    spend = pipeline.BUDGETS[budget]
    spend = dataclasses.replace(spend, grid={"tabular": spend.grid["tabular"], "discrete": []})
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        fitted = pipeline.fit(ds, budget=spend, out=Path(tmp) / "fit", seed=seed, progress=False, quiet=True)
        fit_minutes = (time.perf_counter() - t0) / 60
        t1 = time.perf_counter()
        result = finetune(fitted.out, sepsis.GYM_ID, stages * patients, stages=stages, blocks=blocks, data=ds,
                          out=Path(tmp) / "finetune", seed=seed, quiet=True)
    behaviour = float(ds.metadata["true_values"]["behavior"])
    rows = result.stages
    deployed_true = [r["true_value"] for r in rows]
    s = result.summary
    return {"seed": seed, "fit": fitted.decision, "start": s["start"], "start_true": s["start_value"],
            "stages": [{"gate": r["gate"]["decision"], "gain": [r["gate"].get(k) for k in ("gain", "gain_lower", "gain_upper")],
                        "policy": r["policy"], "true": r["true_value"], "realised": r["realised"],
                        "rolled_back_after": r["rolled_back_after"], "true_after": r["true_value_after"]} for r in rows],
            "scratch_true": [r["true_value"] for r in result.tracks["scratch"]],
            "final_true": s["final_true_value"], "scratch_final_true": s["scratch_final_true_value"],
            "best_deployed_true": max(deployed_true), "behaviour_true": behaviour,
            "rollbacks": s["rollbacks"], "deployed": s["deployed"], "dip": s["dip"], "true_dip": s["true_dip"],
            "regret_vs_start": s["regret_vs_start"], "regret_vs_scratch": s["regret_vs_scratch"],
            "fit_minutes": fit_minutes, "finetune_minutes": (time.perf_counter() - t1) / 60}


def below(r: dict) -> int:
    """Stages that put a new policy in place (a gate's deploy, or stage 1 after a fit that
    deployed) whose true value is below the clinicians'."""
    new = [x for x in r["stages"] if x["gate"] == "deploy" or (x["gate"] == "start" and r["fit"] != "behavior")]
    return sum(x["true"] < r["behaviour_true"] for x in new)


def summarise(rows: list[dict]) -> dict:
    final = np.asarray([r["final_true"] for r in rows])
    start = np.asarray([r["start_true"] for r in rows])
    return {"seeds": len(rows), "stages_below_behaviour": int(sum(below(r) for r in rows)),
            "mean_start_true": float(start.mean()), "mean_final_true": float(final.mean()),
            "mean_scratch_final_true": float(np.mean([r["scratch_final_true"] for r in rows])),
            "share_of_the_way_to_optimal": float(np.mean((final - start) / (0.8754 - start))),
            "rollbacks": int(sum(r["rollbacks"] for r in rows)), "deployed": int(sum(r["deployed"] for r in rows)),
            "mean_regret_vs_start": float(np.mean([r["regret_vs_start"] for r in rows])),
            "mean_regret_vs_scratch": float(np.mean([r["regret_vs_scratch"] for r in rows]))}


def write(a, rows: list[dict]) -> None:
    doc = record(a.out, f"benchmarks/finetune_sepsis.py --seeds {a.seeds} --first-seed {a.first_seed} --budget "
                        f"{a.budget} --stages {a.stages} --patients {a.patients} --blocks {a.blocks}", rows, summarise)
    if doc is None:
        return
    out, commit, summary = Path(a.out), doc["commit"], doc["summary"]
    lines = [f"# tether finetune on ICU-Sepsis ({a.stages} stages of {a.patients:,} patients)", "",
             f"`{doc['command']}` at {commit}, {doc['date']}, {doc['machine']}. True survival of the policy "
             "each stage deployed (exact, from the MDP); the clinicians' is "
             f"{rows[0]['behaviour_true']:.4f}, the optimal 0.8754.", "",
             "| log seed | fit | start (true) | stages: gate → true value | rollbacks | final (true) | "
             "scratch final (true) | dip (realised) | regret vs start | regret vs scratch | minutes (fit + finetune) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        st = "; ".join(f"{x['gate']} → {x['true']:.4f}" + (f" (rolled back after {x['rolled_back_after']})"
                                                          if x["rolled_back_after"] else "") for x in r["stages"])
        lines.append(f"| {r['seed']} | {r['fit']} | {r['start']} ({r['start_true']:.4f}) | {st} | {r['rollbacks']} | "
                     f"{r['final_true']:.4f} | {r['scratch_final_true']:.4f} | {r['dip']:.4f} | "
                     f"{r['regret_vs_start']:+.1f} | {r['regret_vs_scratch']:+.1f} | "
                     f"{r['fit_minutes']:.1f} + {r['finetune_minutes']:.1f} |")
    s = summary
    lines += ["", f"Stages that deployed a policy below the clinicians': {s['stages_below_behaviour']}; mean true "
                  f"survival {s['mean_start_true']:.4f} at the start, {s['mean_final_true']:.4f} at the end "
                  f"({100 * s['share_of_the_way_to_optimal']:.1f}% of the way from the start to the optimal), "
                  f"{s['mean_scratch_final_true']:.4f} from scratch; {s['deployed']} gates deployed, "
                  f"{s['rollbacks']} rollbacks over {s['seeds']} seeds. Regrets are in patients (survivals).", ""]
    atomic_write(out / "results.md", "\n".join(lines).encode())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--first-seed", type=int, default=0,
                   help="log seeds FIRST..FIRST+SEEDS-1; with --out, rows of other seeds already there are kept")
    p.add_argument("--budget", default="standard", help="the fit's budget (its SPIBB grid and OPE effort)")
    p.add_argument("--stages", type=int, default=5)
    p.add_argument("--patients", type=int, default=2_000, help="patients per stage")
    p.add_argument("--blocks", type=int, default=5)
    p.add_argument("--out", help="folder for results.json and results.md")
    a = p.parse_args()
    rows = []
    if a.out and (Path(a.out) / "results.json").exists():
        mine = range(a.first_seed, a.first_seed + a.seeds)
        rows = [r for r in json.loads((Path(a.out) / "results.json").read_text())["rows"] if r["seed"] not in mine]
    for s in range(a.first_seed, a.first_seed + a.seeds):
        r = one(s, a.budget, a.stages, a.patients, a.blocks)
        rows.append(r)
        print(f"seed {s}: fit {r['fit']}, start {r['start_true']:.4f}, stages "
              + ", ".join(f"{x['gate']}→{x['true']:.4f}" for x in r["stages"])
              + f"; final {r['final_true']:.4f} (scratch {r['scratch_final_true']:.4f}); rollbacks {r['rollbacks']}; "
              f"{r['fit_minutes']:.1f}+{r['finetune_minutes']:.1f} min", flush=True)
        write(a, rows)


if __name__ == "__main__":
    main()
