"""The state-shift check (tether.ope.shift) against the real environment on locomotion sets.

For each dataset, runs of several algorithms are trained (one seed each, --steps updates, MLP
256×256) and each policy goes through `tether.ope.shift`: the share of its states, predicted by
the dynamics model fitted on the data over the check's horizon, that lie off the data. The same
policy is then rolled out in the real environment (--episodes episodes from env seeds 1,000,000
on, for the same horizon) and the share of its *real* states off the data is measured with the
same nearest-neighbour threshold: the check's prediction against what happens. An episode that
ends (a fall) stops counting at its end, in the model (its termination head) and in the real
environment; the share of episodes still running after the horizon is printed for both. The return of the full episodes (time limit 1 000) is printed next to it. Writes OUT.json and
OUT.md.

    python benchmarks/shift.py --datasets hopper-medium-replay-v0 --out benchmarks/results/shift
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import tether
from scores import machine  # benchmarks/ is the script's folder: one definition of the machine line
from tether.atomic import atomic_write
from tether.engine import train
from tether.envs import suite
from tether.ope import run_policies, shift
from tether.ope.selection import draw_actions
from tether.rollouts import evaluate as rollout_returns
from tether.rollouts import make_vector_env

EVAL_SEED = 1_000_000


def real_off_data(check: shift.ShiftCheck, policy, env_id: str, episodes: int, seed: int) -> dict:
    """Per step, the share of the live real episodes' states that are off the data."""
    env = make_vector_env(env_id, episodes)
    rng = np.random.default_rng(seed)
    try:
        obs, _ = env.reset(seed=[seed + e for e in range(episodes)])
        live = np.ones(episodes, bool)
        by_step, counts = [], []
        for _ in range(check.horizon):
            obs, _, term, trunc, _ = env.step(draw_actions(policy, np.asarray(obs, np.float32), rng)
                                              .astype(np.float32))
            live &= ~(term | trunc)  # the state after an end is the next episode's: not counted
            dist = check.neighbours(check.model.normalize(np.asarray(obs, np.float32)))[0]
            off = dist > check.threshold
            by_step.append(float(off[live].mean()) if live.any() else float("nan"))
            counts.append(int(live.sum()))
    finally:
        env.close()
    total = sum(counts)
    share = sum(s * n for s, n in zip(by_step, counts, strict=True) if n) / max(total, 1)
    return {"off_data": float(share), "off_data_by_step": by_step, "live_by_step": counts}


def running(counts: list[int], episodes: int) -> float:
    """The share of the episodes still running at the last step of the horizon."""
    return counts[-1] / episodes if counts else float("nan")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--datasets", default="hopper-medium-replay-v0")
    p.add_argument("--algos", default="bc,td3,td3bc,iql")
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--out", default="benchmarks/results/shift")
    args = p.parse_args()
    results = {"machine": machine(), "steps": args.steps, "episodes": args.episodes, "datasets": {}}
    for name in args.datasets.split(","):
        t0 = time.perf_counter()
        data = tether.load(name)
        env_id = data.metadata["env_id"]
        gamma = float(data.metadata.get("gamma", 0.99))
        check = shift.prepare_check(data, gamma, seed=0)
        control = check.control()
        rows = []
        for algo in args.algos.split(","):
            run = train(data, algo, {"hidden": (256, 256)}, steps=args.steps, progress=False)
            (policy,) = run_policies(run, dataset=data)
            model = check.report(policy, control)
            real = real_off_data(check, policy, env_id, args.episodes, EVAL_SEED)
            ret = rollout_returns(run, env_id, episodes=args.episodes, seed=EVAL_SEED)
            score = suite.normalized_score(env_id, ret.mean)
            rows.append({"algo": algo, "model": model, "real": real, "return": float(ret.mean[0]),
                         "normalized": None if score is None else float(score[0])})
            print(f"{name} {algo:6s} model off-data {100 * model['off_data']:5.1f}% (control "
                  f"{100 * model['off_data_control']:.1f}%, flagged {model['flagged']})  real "
                  f"{100 * real['off_data']:5.1f}%  running at H: model {100 * running(model['running_by_step'], model['starts']):.0f}% "
                  f"real {100 * running(real['live_by_step'], args.episodes):.0f}%  return {rows[-1]['return']:.1f}", flush=True)
        results["datasets"][name] = {"horizon": check.horizon, "threshold": check.threshold,
                                     "starts": int(len(check.starts)), "model_loss": check.model.loss,
                                     "rows": rows, "seconds": time.perf_counter() - t0}
    atomic_write(f"{args.out}.json", json.dumps(results, indent=1).encode())
    lines = [f"One training seed per algorithm, {args.steps} updates, 256×256; {machine()}.", "",
             "| dataset | algo | predicted off-data (model) | control (model) | flagged | real off-data | "
             "running at H (model / real) | return (normalized) |", "|---|---|---|---|---|---|---|---|"]
    for name, d in results["datasets"].items():
        for r in d["rows"]:
            m = r["model"]
            norm = "" if r["normalized"] is None else f" ({r['normalized']:.0f})"
            lines.append(f"| `{name}` | {r['algo']} | {100 * m['off_data']:.1f}% | {100 * m['off_data_control']:.1f}% "
                         f"| {'yes' if m['flagged'] else 'no'} | {100 * r['real']['off_data']:.1f}% | "
                         f"{100 * running(m['running_by_step'], m['starts']):.0f}% / "
                         f"{100 * running(r['real']['live_by_step'], results['episodes']):.0f}% | "
                         f"{r['return']:.1f}{norm} |")
    atomic_write(f"{args.out}.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))


if __name__ == "__main__":
    main()
