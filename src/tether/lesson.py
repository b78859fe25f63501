"""`tether lesson`: the lesson's claims reproduced as numbers, every value computed exactly.

Part 1 is the two-state MDP: the optimal and behaviour values, the dataset's counts, naive
Q-iteration with the unseen pair at its extrapolated value, the engine's naive DQN and BC.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from tether.atomic import atomic_write
from tether.envs import tabular
from tether.envs import two_state as ts
from tether.train import train

EXTRAPOLATED_Q = 5.0  # the lesson's "say 5" for Q(s2, a2)


def run(out: str | Path = "runs/lesson", *, quick: bool = False, seeds: int = 5, episodes: int = 100,
        seed: int = 0, progress: bool = True) -> dict:
    """Run the lesson and write OUT/lesson.json (and the runs under OUT/two_state/)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"two_state": two_state(out / "two_state", quick=quick, seeds=seeds,
                                     episodes=episodes, seed=seed, progress=progress)}
    atomic_write(out / "lesson.json", json.dumps(result, indent=2).encode())
    return result


def two_state(folder: Path, *, quick: bool, seeds: int, episodes: int, seed: int, progress: bool) -> dict:
    mdp = ts.mdp()
    v_star, q_star = tabular.value_iteration(mdp)
    v_behavior = tabular.policy_evaluation(mdp, ts.BEHAVIOR)

    s, a, r, s_next, term, _ = ts.sample(episodes, seed)
    counts = np.bincount(s * 2 + a, minlength=4).reshape(2, 2)
    q_init = np.zeros((2, 2))
    q_init[ts.S2, ts.A2] = EXTRAPOLATED_Q
    q_naive, iterations = tabular.offline_q_iteration(s, a, r, s_next, term, q_init, mdp.gamma)
    v_naive = tabular.policy_evaluation(mdp, tabular.greedy(q_naive))

    data = ts.dataset(episodes, seed)
    states = ts.one_hot(np.arange(2))
    value_bound = float(data.rewards.max()) / (1.0 - mdp.gamma)
    steps = {"dqn": 2_000 if quick else 10_000, "bc": 1_000 if quick else 2_000}
    runs = {}
    for name in ("dqn", "bc"):
        shutil.rmtree(folder / name, ignore_errors=True)  # the lesson owns its run folders
        runs[name] = train(data, name, steps=steps[name], seeds=seeds, seed=seed, batch_size=64,
                           chunk_size=500, out=folder / name, progress=progress)

    dqn_seeds = []
    for run_seed, q in zip(runs["dqn"].seeds, runs["dqn"].q_values(states), strict=True):
        v = tabular.policy_evaluation(mdp, tabular.greedy(q))
        final = [m for m in runs["dqn"].metrics if m["seed"] == run_seed][-1]
        dqn_seeds.append({
            "seed": run_seed,
            "q": q.tolist(),
            "q_s2_a2": float(q[ts.S2, ts.A2]),
            "action_at_s2": ts.ACTION_NAMES[int(np.argmax(q[ts.S2]))],
            "v_s1": float(v[ts.S1]),
            "q_data": final["q_data"],
            "q_ood": final["q_ood"],
        })
    bc_seeds = []
    for run_seed, pi in zip(runs["bc"].seeds, runs["bc"].action_probs(states), strict=True):
        v = tabular.policy_evaluation(mdp, pi)
        bc_seeds.append({"seed": run_seed, "policy": pi.tolist(), "v_s1": float(v[ts.S1])})

    result = {
        "gamma": mdp.gamma,
        "value_bound": value_bound,
        "optimal": {
            "v_s1": float(v_star[ts.S1]),
            "action_at_s1": ts.ACTION_NAMES[int(np.argmax(q_star[ts.S1]))],
            "action_at_s2": ts.ACTION_NAMES[int(np.argmax(q_star[ts.S2]))],
            "q": q_star.tolist(),
        },
        "behavior": {"v_s1": float(v_behavior[ts.S1]), "policy": ts.BEHAVIOR.tolist()},
        "dataset": {"episodes": episodes, "steps": int(len(s)), "seed": seed},
        "dataset_counts": {
            f"{ts.STATE_NAMES[i]},{ts.ACTION_NAMES[j]}": int(counts[i, j])
            for i in range(2) for j in range(2)
        },
        "naive_q": {
            "q_s2_a2_init": EXTRAPOLATED_Q,
            "q_s2_a2": float(q_naive[ts.S2, ts.A2]),
            "q": q_naive.tolist(),
            "action_at_s2": ts.ACTION_NAMES[int(np.argmax(q_naive[ts.S2]))],
            "v_s1": float(v_naive[ts.S1]),
            "iterations": iterations,
        },
        "naive_dqn": {
            "steps": steps["dqn"],
            "run": str(folder / "dqn"),
            "seeds": dqn_seeds,
            "greedy_a2_at_s2": sum(d["action_at_s2"] == "a2" for d in dqn_seeds),
        },
        "bc": {
            "steps": steps["bc"],
            "run": str(folder / "bc"),
            "v_s1": float(np.mean([b["v_s1"] for b in bc_seeds])),
            "seeds": bc_seeds,
        },
    }
    result["findings"] = findings(result)
    return result


def findings(res: dict) -> list[str]:
    """What the numbers say, in words, including where a claim of the lesson does not show."""
    true_q = res["optimal"]["q"][ts.S2][ts.A2]
    nq, dq, bc = res["naive_q"], res["naive_dqn"], res["bc"]
    lines = [
        f"Optimal V(s1) = {res['optimal']['v_s1']:.3f}; the behaviour policy's V(s1) = "
        f"{res['behavior']['v_s1']:.3f}. The data holds (s2, a2) {res['dataset_counts']['s2,a2']} times.",
        f"Naive Q-iteration: Q(s2, a2) starts at {nq['q_s2_a2_init']:g} and nothing in the data moves it "
        f"(true value {true_q:g}); the max backs it up to Q(s1, a1) = {nq['q'][0][0]:.2f}, the greedy "
        f"policy takes {nq['action_at_s2']} at s2 and its true V(s1) = {nq['v_s1']:.3f}.",
    ]
    vals = [d["q_s2_a2"] for d in dq["seeds"]]
    q_a1 = [d["q"][ts.S2][ts.A1] for d in dq["seeds"]]
    n = len(vals)
    lines.append(
        f"Naive DQN ({dq['steps']} steps, {n} seeds): the network invents Q(s2, a2) between "
        f"{min(vals):.2f} and {max(vals):.2f} (true value {true_q:g}, never in the data)."
    )
    flipped = dq["greedy_a2_at_s2"]
    if flipped:
        lines.append(
            f"In {flipped} of {n} seeds the invented value beats Q(s2, a1) and the greedy policy "
            f"takes a2 at s2, as the lesson warns."
        )
    if flipped < n:
        lines.append(
            f"In {n - flipped} of {n} seeds the invented value stays below Q(s2, a1) "
            f"(≈{np.mean(q_a1):.2f}), so the greedy action is still a1: here the extrapolation is real "
            f"but too small to flip the choice. The lesson's −9 needs the invented value above 1; "
            f"with a neural network it depends on how the a2 output generalises from s1, where the "
            f"data trains it towards {res['optimal']['q'][0][1]:.2f}."
        )
    lines.append(
        f"BC: mean true V(s1) = {bc['v_s1']:.3f} over {len(bc['seeds'])} seeds, close to the "
        f"behaviour's {res['behavior']['v_s1']:.3f}: safe, and bounded by the data."
    )
    return lines


def render(result: dict):
    """Rich renderables for the terminal."""
    from rich.table import Table
    from rich.text import Text

    res = result["two_state"]
    t = Table(title="The lesson's two-state MDP (γ = 0.9), values exact from s1")
    for col in ("policy", "V(s1)", "Q(s2, a2)", "action at s2", "how"):
        t.add_column(col)
    t.add_row("optimal", f"{res['optimal']['v_s1']:.3f}", f"{res['optimal']['q'][1][1]:.1f}",
              res["optimal"]["action_at_s2"], "value iteration")
    t.add_row("behaviour", f"{res['behavior']['v_s1']:.3f}", "—", "a1", "linear solve")
    nq = res["naive_q"]
    t.add_row("naive Q-iteration", f"{nq['v_s1']:.3f}", f"{nq['q_s2_a2']:.2f}", nq["action_at_s2"],
              f"unseen pair starts at {nq['q_s2_a2_init']:g}")
    for d in res["naive_dqn"]["seeds"]:
        t.add_row(f"naive DQN seed {d['seed']}", f"{d['v_s1']:.3f}", f"{d['q_s2_a2']:.2f}",
                  d["action_at_s2"], f"{res['naive_dqn']['steps']} steps")
    t.add_row("BC (mean of seeds)", f"{res['bc']['v_s1']:.3f}", "—", "a1", f"{res['bc']['steps']} steps")
    counts = ", ".join(f"({k}): {v}" for k, v in res["dataset_counts"].items())
    return [t, Text(f"dataset: {res['dataset']['episodes']} episodes, {res['dataset']['steps']} steps; {counts}"),
            *[Text("• " + line) for line in res["findings"]]]
