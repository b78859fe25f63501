"""An offline run (IQL by default; --algo cql or calql) continued online with a mixed replay
(tether.online.finetune_online): the normalized score of every seed's greedy policy before and
after, the dip of the online episodes below the offline start and the regret against it, on one
set of the benchmark suite (continuous, or discrete with --epsilon for its ε-greedy acting).

    .venv/bin/python benchmarks/finetune_online.py --dataset hopper-medium-replay-v0 --out benchmarks/results/finetune-online

Per seed: the offline algorithm (its defaults, 256×256) for --offline-steps updates, all seeds vmapped; the
greedy policy scored over --eval-episodes episodes from env seeds 1 000 000 onwards ("before");
then --online-steps environment steps per seed (one update per step after the first chunk, batches
half from the log, half from the seed's own episodes, as RLPD), scored the same way ("after").
The dip: how far the mean return of the episodes finished in a chunk, acting with the algorithm's own
exploring (stochastic) policy, fell below "before" at its lowest; 0 where it never did. The regret
against the start: "before" times the online episodes that finished, less their return
(tether.online.run_summary, tether finetune's definitions, here in normalized points and from this
script's evaluation seeds). With
--stages K (2 or more) the online steps run through tether.online.staged instead, in K stages under
its rollback rule, and the output adds each stage's realised return and rollback per seed
(files named SET-stagesK; another algorithm than IQL adds -ALGO). With --gate as well, each stage
ends with tether.ope.stages.stage_gate (FQE's paired gain over the stage's start), and the output
adds each decision (files named SET-stagesK-gated). --tag T appends -T to the files' names.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

import tether  # noqa: E402
from scores import machine  # noqa: E402  (benchmarks/ is the script's folder)
from tether.envs.suite import normalized_score, reference  # noqa: E402
from tether.online import Tally, finetune_online, run_summary, stage_counts, staged  # noqa: E402
from tether.ope.stages import stage_gate  # noqa: E402

EVAL_SEED = 1_000_000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", default="hopper-medium-replay-v0")
    p.add_argument("--algo", default="iql", choices=sorted(set(tether.algos.names("discrete")) | {
        n for n in tether.algos.names("continuous") if tether.algos.get(n, "continuous").explores}))
    p.add_argument("--epsilon", type=float, default=0.0, help="a discrete set: the share of random actions online")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--offline-steps", type=int, default=20_000)
    p.add_argument("--online-steps", type=int, default=20_000)
    p.add_argument("--offline-share", type=float, default=0.5)
    p.add_argument("--chunk", type=int, default=1_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--stages", type=int, default=1, help="2 or more: tether.online.staged, with its rollback rule")
    p.add_argument("--margin", type=float, default=None, help="the rollback margin (default: staged's)")
    p.add_argument("--gate", action="store_true", help="with --stages: end each stage with the FQE gate")
    p.add_argument("--tag", default="", help="appended to the output files' names (e.g. 100k)")
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    ds = tether.load(a.dataset)
    env_id = ds.metadata["env_id"]
    t0 = time.perf_counter()
    offline = tether.train(ds, a.algo, steps=a.offline_steps, seeds=a.seeds, progress=False, diagnostics=False)
    t_off = time.perf_counter() - t0
    before = tether.evaluate(offline, env_id, episodes=a.eval_episodes, seed=EVAL_SEED)
    chunks = []
    t0 = time.perf_counter()
    stages = None
    if a.stages > 1:
        gate = stage_gate() if a.gate else None
        tuned, stages = staged(offline, env_id, a.online_steps, ds, stages=a.stages, margin=a.margin,
                               offline_share=a.offline_share, chunk_size=a.chunk, progress=False, gate=gate,
                               epsilon=a.epsilon)
        lines_of = [[m for m in tuned.metrics if m["seed"] == s] for s in offline.seeds]
        online = stage_counts(stages["rows"], offline.seeds)
    else:
        tally = Tally(len(offline.seeds))

        def seen(chunk):
            chunks.append(chunk)
            tally(chunk)

        tuned = finetune_online(offline, env_id, steps=a.online_steps, offline=ds, offline_share=a.offline_share,
                                chunk_size=a.chunk, progress=False, on_chunk=seen, epsilon=a.epsilon)
        lines_of = [[c.lines[i] for c in chunks] for i in range(len(offline.seeds))]
        online = tally.counts
    t_on = time.perf_counter() - t0
    after = tether.evaluate(tuned, env_id, episodes=a.eval_episodes, seed=EVAL_SEED)

    def score(x):
        return np.asarray(normalized_score(env_id, x), np.float64)

    points = 100.0 / float(np.subtract(*reference(env_id)[::-1]))  # normalized points per unit of return
    report = run_summary(offline.seeds, [m for lines in lines_of for m in lines], online, before, after)
    rows = []
    for i, (s, r) in enumerate(zip(offline.seeds, report["seeds"], strict=True)):
        curve = [None if line["episode_return"] is None else round(float(score(line["episode_return"])), 2)
                 for line in lines_of[i]]
        rows.append({"seed": s, "before": round(r["start"]["normalized"], 2), "after": round(r["final"]["normalized"], 2),
                     "dip": round(points * (r["dip"] or 0.0), 2), "online_curve": curve,
                     "online_episodes": r["online_episodes"], "regret_vs_start": round(points * r["regret_vs_start"], 1),
                     "before_return": round(float(before.mean[i]), 1), "after_return": round(float(after.mean[i]), 1)})
    summary = {"before_mean": round(float(np.mean([r["before"] for r in rows])), 2),
               "after_mean": round(float(np.mean([r["after"] for r in rows])), 2),
               "improved_seeds": int(sum(r["after"] > r["before"] for r in rows)), "seeds": len(rows),
               "dip_mean": round(float(np.mean([r["dip"] for r in rows])), 2),
               "regret_vs_start_mean": round(float(np.mean([r["regret_vs_start"] for r in rows])), 1),
               "offline_minutes": round(t_off / 60, 1), "online_minutes": round(t_on / 60, 1)}
    if stages is not None:
        summary["rollbacks"] = stages["rollbacks"]
        summary["online_steps_acted"] = int(tuned.step)
        summary["gate_keeps"] = stages["gate_keeps"] if a.gate else None
    print(json.dumps({"summary": summary, "rows": rows, "stages": stages}, indent=1), flush=True)
    if a.out is None:
        return
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=ROOT).stdout.strip()
    command = (f"benchmarks/finetune_online.py --dataset {a.dataset}"
               + ("" if a.algo == "iql" else f" --algo {a.algo}") + (f" --epsilon {a.epsilon}" if a.epsilon else "")
               + f" --seeds {a.seeds} --offline-steps "
               f"{a.offline_steps} --online-steps {a.online_steps} --offline-share {a.offline_share} "
               f"--chunk {a.chunk} --eval-episodes {a.eval_episodes}"
               + (f" --stages {a.stages}" + ("" if a.margin is None else f" --margin {a.margin}")
                  + (" --gate" if a.gate else "") if stages else ""))
    name = ((a.dataset if stages is None else f"{a.dataset}-stages{a.stages}") + ("-gated" if stages and a.gate else "")
            + ("" if a.algo == "iql" else f"-{a.algo}") + (f"-{a.tag}" if a.tag else ""))
    doc = {"command": command, "algo": a.algo, "commit": commit, "date": time.strftime("%Y-%m-%d"),
           "machine": machine(), "env_id": env_id, "summary": summary, "rows": rows, "stages": stages}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"{name}.json").write_text(json.dumps(doc, indent=1))
    lines = [f"# Offline {a.algo} fine-tuned online on {a.dataset}", "",
             f"`{command}` at {commit}, {doc['date']}, {doc['machine']}. Normalized scores of each seed's greedy "
             f"policy over {a.eval_episodes} episodes (env seeds {EVAL_SEED:,} on) in {env_id}; the dip is the "
             "lowest chunk mean of the exploring policy's online episodes below the offline start; the regret, the "
             "start's score times the finished online episodes less their scores (negative: they did better).", "",
             "| seed | offline start | after fine-tuning | dip | online episodes | regret against the start |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['seed']} | {r['before']:.1f} | {r['after']:.1f} | {r['dip']:.1f} | {r['online_episodes']} | "
              f"{r['regret_vs_start']:+,.0f} |" for r in rows]
    lines += ["", f"Mean {summary['before_mean']:.1f} → {summary['after_mean']:.1f}; above the start in "
                  f"{summary['improved_seeds']} of {summary['seeds']} seeds; mean dip {summary['dip_mean']:.1f}; "
                  f"mean regret against the start {summary['regret_vs_start_mean']:+,.0f}. "
                  f"Offline training {summary['offline_minutes']} min, online {summary['online_minutes']} min.", ""]
    if stages is not None:
        lines += [f"In {a.stages} stages under the rollback rule (margin {stages['margin']:.4g} in return; the "
                  f"behaviour's episode returns {stages['behavior']['mean']:.4g}, lower bound "
                  f"{stages['behavior']['lower']:.4g}): {stages['rollbacks']} rollbacks, "
                  f"{int(tuned.step):,} of {a.online_steps:,} steps per seed acted"
                  + (f"; the gate kept the stage's start {stages['gate_keeps']} times." if a.gate else "."), "",
                  "| stage | seed | steps | episodes | realised return | floor | rolled back | gate: FQE gain [95 %] |",
                  "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['stage']} | {r['seed']} | {r['steps']:,} | {r['episodes']} | "
                  + ("—" if r["realised"] is None else f"{r['realised']:.1f}") + " | "
                  + ("—" if r["floor"] is None else f"{r['floor']:.1f}") + " | "
                  + ("yes" if r["rolled_back"] else "no") + " | " + _gate_cell(r.get("gate")) + " |"
                  for r in stages["rows"]]
        lines.append("")
    (a.out / f"{name}.md").write_text("\n".join(lines))


def _gate_cell(g: dict | None) -> str:
    if g is None:
        return "—"
    bounds = "" if g["gain_lower"] is None else f" [{g['gain_lower']:.1f}, {g['gain_upper']:.1f}]"
    return f"{'deploy' if g['deploy'] else 'keep'}: {g['gain']:+.1f}{bounds}"


if __name__ == "__main__":
    main()
