"""Offline IQL continued online with a mixed replay (tether.online.finetune_online): the normalized
score of every seed's greedy policy before and after, and the dip of the online episodes below
the offline start, on one set of the continuous suite.

    .venv/bin/python benchmarks/finetune_online.py --dataset hopper-medium-replay-v0 --out benchmarks/results/finetune-online

Per seed: offline IQL (its defaults, 256×256) for --offline-steps updates, all seeds vmapped; the
greedy policy scored over --eval-episodes episodes from env seeds 1 000 000 onwards ("before");
then --online-steps environment steps per seed (one update per step after the first chunk, batches
half from the log, half from the seed's own episodes, as RLPD), scored the same way ("after").
The dip: how far the mean return of the episodes finished in a chunk, acting with IQL's own
exploring (stochastic) policy, fell below "before" at its lowest; 0 where it never did.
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
from tether.envs.suite import normalized_score  # noqa: E402
from tether.online import finetune_online  # noqa: E402

EVAL_SEED = 1_000_000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", default="hopper-medium-replay-v0")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--offline-steps", type=int, default=20_000)
    p.add_argument("--online-steps", type=int, default=20_000)
    p.add_argument("--offline-share", type=float, default=0.5)
    p.add_argument("--chunk", type=int, default=1_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    ds = tether.load(a.dataset)
    env_id = ds.metadata["env_id"]
    t0 = time.perf_counter()
    offline = tether.train(ds, "iql", steps=a.offline_steps, seeds=a.seeds, progress=False, diagnostics=False)
    t_off = time.perf_counter() - t0
    before = tether.evaluate(offline, env_id, episodes=a.eval_episodes, seed=EVAL_SEED)
    chunks = []
    t0 = time.perf_counter()
    tuned = finetune_online(offline, env_id, steps=a.online_steps, offline=ds, offline_share=a.offline_share,
                            chunk_size=a.chunk, progress=False, on_chunk=chunks.append)
    t_on = time.perf_counter() - t0
    after = tether.evaluate(tuned, env_id, episodes=a.eval_episodes, seed=EVAL_SEED)

    def score(x):
        return np.asarray(normalized_score(env_id, x), np.float64)

    rows = []
    for i, s in enumerate(offline.seeds):
        online = [line["episode_return"] for c in chunks for line in c.lines[i:i + 1]]
        curve = [None if r is None else round(float(score(r)), 2) for r in online]
        start = float(score(before.mean[i]))
        low = min((c for c in curve if c is not None), default=start)
        rows.append({"seed": s, "before": round(start, 2), "after": round(float(score(after.mean[i])), 2),
                     "dip": round(max(0.0, start - low), 2), "online_curve": curve,
                     "before_return": round(float(before.mean[i]), 1), "after_return": round(float(after.mean[i]), 1)})
    summary = {"before_mean": round(float(np.mean([r["before"] for r in rows])), 2),
               "after_mean": round(float(np.mean([r["after"] for r in rows])), 2),
               "improved_seeds": int(sum(r["after"] > r["before"] for r in rows)), "seeds": len(rows),
               "dip_mean": round(float(np.mean([r["dip"] for r in rows])), 2),
               "offline_minutes": round(t_off / 60, 1), "online_minutes": round(t_on / 60, 1)}
    print(json.dumps({"summary": summary, "rows": rows}, indent=1), flush=True)
    if a.out is None:
        return
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=ROOT).stdout.strip()
    command = (f"benchmarks/finetune_online.py --dataset {a.dataset} --seeds {a.seeds} --offline-steps "
               f"{a.offline_steps} --online-steps {a.online_steps} --offline-share {a.offline_share} "
               f"--chunk {a.chunk} --eval-episodes {a.eval_episodes}")
    doc = {"command": command, "commit": commit, "date": time.strftime("%Y-%m-%d"),
           "machine": machine(), "env_id": env_id, "summary": summary, "rows": rows}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"{a.dataset}.json").write_text(json.dumps(doc, indent=1))
    lines = [f"# Offline IQL fine-tuned online on {a.dataset}", "",
             f"`{command}` at {commit}, {doc['date']}, {doc['machine']}. Normalized scores of each seed's greedy "
             f"policy over {a.eval_episodes} episodes (env seeds {EVAL_SEED:,} on) in {env_id}; the dip is the "
             "lowest chunk mean of the exploring policy's online episodes below the offline start.", "",
             "| seed | offline start | after fine-tuning | dip |", "|---|---|---|---|"]
    lines += [f"| {r['seed']} | {r['before']:.1f} | {r['after']:.1f} | {r['dip']:.1f} |" for r in rows]
    lines += ["", f"Mean {summary['before_mean']:.1f} → {summary['after_mean']:.1f}; above the start in "
                  f"{summary['improved_seeds']} of {summary['seeds']} seeds; mean dip {summary['dip_mean']:.1f}. "
                  f"Offline training {summary['offline_minutes']} min, online {summary['online_minutes']} min.", ""]
    (a.out / f"{a.dataset}.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
