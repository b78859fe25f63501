"""`tether fit` on ICU-Sepsis logs drawn with several seeds, against the exact values.

For each log seed: the clinicians' log (20,000 patients by default, as icu-sepsis-v0 but drawn
from that seed), `tether.fit` at a budget, and the truth from the MDP's linear solve: the true
survival of what fit recommends (the deployed candidate, BC, or the clinicians' own policy),
whether the interval fit reports for it covers that truth, and the best and mean true value
among the candidates. Prints a table and writes JSON and markdown:

    .venv/bin/python benchmarks/fit_sepsis.py --seeds 5 --budget standard --out benchmarks/results/fit-sepsis
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from tether.atomic import atomic_write


def log(level: str, seed: int, patients: int | None):
    """The level's log drawn from `seed` (icu-sepsis-v0 itself is drawn from its name)."""
    from tether.envs import sepsis

    name = {"clinicians": "icu-sepsis-v0", "sharp": "icu-sepsis-sharp-v0"}[level]
    ds = sepsis.SETS.generate(name, level, None, lambda _: 7_919 * (seed + 1))
    if patients is not None:
        ds = ds.first_episodes(patients)
    return dataclasses.replace(ds.with_metadata(**sepsis.SETS.extra_metadata(level)),
                               origin=f"{name} (log seed {seed})")


def one(level: str, seed: int, budget: str, patients: int | None) -> dict:
    from tether.pipeline import fit

    ds = log(level, seed, patients)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        result = fit(ds, budget=budget, out=Path(tmp) / "fit", seed=seed, progress=False, quiet=True)
    minutes = (time.perf_counter() - t0) / 60
    behaviour_true = float(ds.metadata["true_values"]["behavior"])
    chosen = result.chosen
    true = behaviour_true if chosen is None else float(chosen["true_value"])
    lower, upper = ((result.behavior["lower"], result.behavior["upper"]) if chosen is None
                    else (chosen["lower"], chosen["upper"]))
    candidates = [r for r in result.candidates if "true_value" in r]
    return {"seed": seed, "decision": result.decision, "method": result.method,
            "choice": None if chosen is None else chosen["policy"],
            "spibb_true": {r["policy"]: r["true_value"] for r in candidates if r["algo"] == "spibb"},
            "true": true, "behaviour_true": behaviour_true, "estimate_lower": lower, "estimate_upper": upper,
            "covers": bool(lower is not None and lower <= true <= upper),
            "gain": None if chosen is None else [chosen.get("gain"), chosen.get("gain_lower"), chosen.get("gain_upper")],
            "best_candidate_true": max(r["true_value"] for r in candidates),
            "mean_candidate_true": float(np.mean([r["true_value"] for r in candidates])),
            "minutes": minutes, "episodes": ds.num_episodes, "reason": result.reason}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--first-seed", type=int, default=0,
                   help="run log seeds FIRST..FIRST+SEEDS-1; with --out, rows of other seeds already there are kept")
    p.add_argument("--budget", default="standard")
    p.add_argument("--level", default="clinicians", choices=["clinicians", "sharp"])
    p.add_argument("--patients", type=int, help="the log's first N patients (default: all)")
    p.add_argument("--out", help="folder for results.json and results.md")
    a = p.parse_args()
    rows = []
    if a.out and (Path(a.out) / "results.json").exists():
        kept = json.loads((Path(a.out) / "results.json").read_text())
        mine = range(a.first_seed, a.first_seed + a.seeds)
        rows = [r for r in kept["rows"] if r["seed"] not in mine]
    for s in range(a.first_seed, a.first_seed + a.seeds):
        r = one(a.level, s, a.budget, a.patients)
        rows.append(r)
        print(f"seed {s}: {r['decision']:8} {str(r['choice']):24} true {r['true']:.4f} "
              f"(behaviour {r['behaviour_true']:.4f}) interval [{r['estimate_lower']:.4f}, "
              f"{r['estimate_upper']:.4f}] covers {r['covers']}; best candidate {r['best_candidate_true']:.4f}; "
              f"{r['minutes']:.1f} min", flush=True)
        r["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                     text=True).stdout.strip()
        write(a, rows)


def summarise(rows: list[dict]) -> dict:
    true = np.asarray([r["true"] for r in rows])
    return {"never_harm": bool(np.all(true >= np.asarray([r["behaviour_true"] for r in rows]) - 1e-12)),
            "mean_true": float(true.mean()), "coverage": float(np.mean([r["covers"] for r in rows])),
            "decisions": {d: sum(r["decision"] == d for r in rows) for d in ("deploy", "bc", "behavior")},
            "seeds": len(rows)}


def record(out: str | None, command: str, rows: list[dict], summarise) -> dict | None:
    """Sort the rows by seed, print their summary and, with `out`, write results.json there (the
    command, commit, date, machine, summary and rows); the document, or None without `out`."""
    rows.sort(key=lambda r: r["seed"])
    summary = summarise(rows)
    print(json.dumps(summary), flush=True)
    if not out:
        return None
    Path(out).mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    doc = {"command": command, "commit": commit, "date": time.strftime("%Y-%m-%d"),
           "machine": f"{platform.machine()}, {os.cpu_count()} cores", "summary": summary, "rows": rows}
    atomic_write(Path(out) / "results.json", json.dumps(doc, indent=1).encode())
    return doc


def write(a, rows: list[dict]) -> None:
    """Print the summary and, with --out, rewrite the results (after every seed: a long run that
    stops keeps what it measured)."""
    doc = record(a.out, f"benchmarks/fit_sepsis.py --seeds {a.seeds} --first-seed {a.first_seed} --budget "
                        f"{a.budget} --level {a.level}" + (f" --patients {a.patients}" if a.patients else ""),
                 rows, summarise)
    if doc is None:
        return
    out, commit, summary = Path(a.out), doc["commit"], doc["summary"]
    lines = [f"# tether fit on ICU-Sepsis ({a.level} log, {a.budget} budget)", "",
             f"`{doc['command']}` at {commit}, {doc['date']}, {doc['machine']}; rows of other runs keep "
             "their own `commit` in results.json.", "",
             "| log seed | method | decision | recommended | true survival | behaviour's | interval | covers | "
             "best candidate | SPIBB candidates (true) | minutes |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        spibb = ", ".join(f"{k.split('/')[0]} {v:.4f}" for k, v in r.get("spibb_true", {}).items()) or "—"
        lines.append(f"| {r['seed']} | {r.get('method', 'wdr')} | {r['decision']} | {r['choice'] or 'clinicians'} | "
                     f"{r['true']:.4f} | {r['behaviour_true']:.4f} | [{r['estimate_lower']:.4f}, "
                     f"{r['estimate_upper']:.4f}] | {'yes' if r['covers'] else 'no'} | "
                     f"{r['best_candidate_true']:.4f} | {spibb} | {r['minutes']:.1f} |")
    lines += ["", f"Never below the behaviour: {summary['never_harm']}; mean true survival "
                  f"{summary['mean_true']:.4f}; interval coverage {summary['coverage']:.2f} over "
                  f"{summary['seeds']} seeds; decisions {summary['decisions']}.", ""]
    atomic_write(out / "results.md", "\n".join(lines).encode())

if __name__ == "__main__":
    main()
