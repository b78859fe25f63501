"""`tether lesson`: the lesson's claims reproduced as numbers, every value computed exactly.

Part 1 is the two-state MDP: the optimal and behaviour values, the dataset's counts, naive
Q-iteration with the unseen pair at its extrapolated value, the engine's naive DQN and BC.
Part 2 is CartPole on a low-coverage dataset: dqn against bc, bcq, cql and iql; the same dqn
trained online; and the naive failure as the dataset grows.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tether.algos import tabular
from tether.atomic import atomic_write
from tether.data.audit import dataset_gamma
from tether.engine import train
from tether.envs import two_state as ts

EXTRAPOLATED_Q = 5.0  # the lesson's "say 5" for Q(s2, a2)
CARTPOLE_DATASET = "cartpole-narrow-v0"
CARTPOLE_ALGOS = ("dqn", "bc", "bcq", "cql", "iql")
# One network for every method and for online DQN, so only the data and the algorithm differ.
CARTPOLE_CONFIG = {"hidden": (64, 64)}


@dataclass(frozen=True)
class Mode:
    steps: int  # offline updates per seed
    seeds: int
    online_steps: int  # environment steps (one update each) for online dqn
    sizes: tuple[int, ...]  # episodes of the narrow dataset for "a large dataset does not solve it"
    size_seeds: int
    eval_episodes: int
    two_state_hidden: tuple[int, ...] | None = None  # the two-state part's networks; None: the algorithms' defaults


MODES = {
    # quick: 64×64 networks on the two-state MDP (two states need no more; the 256×256 default
    # costs three times as long there)
    "quick": Mode(steps=4_000, seeds=3, online_steps=4_000, sizes=(10, 40, 200), size_seeds=2,
                  eval_episodes=3, two_state_hidden=(64, 64)),
    "default": Mode(steps=25_000, seeds=5, online_steps=25_000, sizes=(10, 40, 200), size_seeds=2,
                    eval_episodes=5),
    "full": Mode(steps=60_000, seeds=5, online_steps=60_000, sizes=(10, 20, 40, 100, 200),
                 size_seeds=5, eval_episodes=10),
}


def run(out: str | Path = "runs/lesson", *, quick: bool = False, full: bool = False,
        seeds: int | None = None, episodes: int = 100, seed: int = 0, progress: bool = True,
        parts: tuple[str, ...] = ("two_state", "cartpole")) -> dict:
    """Run the lesson; write OUT/lesson.json, OUT/lesson.md, figures, and the runs under OUT/."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mode = MODES["quick" if quick else "full" if full else "default"]
    result = {}
    if "two_state" in parts:
        result["two_state"] = two_state(out / "two_state", quick=quick, seeds=seeds or mode.seeds,
                                        episodes=episodes, seed=seed, progress=progress,
                                        hidden=mode.two_state_hidden)
    if "cartpole" in parts:
        result["cartpole"] = cartpole(out / "cartpole", mode, seeds=seeds, seed=seed, progress=progress)
    from tether.report import lesson_report

    lesson_report(result, out)
    atomic_write(out / "lesson.json", json.dumps(result, indent=2).encode())
    return result


def two_state(folder: Path, *, quick: bool, seeds: int, episodes: int, seed: int, progress: bool,
              hidden: tuple[int, ...] | None = None) -> dict:
    mdp = ts.mdp()
    v_star, q_star = tabular.value_iteration(mdp)
    v_behavior = tabular.policy_evaluation(mdp, ts.BEHAVIOR)

    data = ts.dataset(episodes, seed)  # one dataset for the tabular and the neural learners
    s, a = np.argmax(data.observations, axis=1), data.actions
    s_next = np.argmax(data.next_observations, axis=1)  # terminal rows: never bootstrapped
    counts = np.bincount(s * 2 + a, minlength=4).reshape(2, 2)
    q_init = np.zeros((2, 2))
    q_init[ts.S2, ts.A2] = EXTRAPOLATED_Q
    q_naive, iterations = tabular.offline_q_iteration(s, a, data.rewards.astype(np.float64), s_next,
                                                      data.terminals, q_init, mdp.gamma)
    v_naive = tabular.policy_evaluation(mdp, tabular.greedy(q_naive))

    states = ts.one_hot(np.arange(2))
    value_bound = float(data.rewards.max()) / (1.0 - mdp.gamma)
    steps = {"dqn": 2_000 if quick else 10_000, "bc": 1_000 if quick else 2_000}
    runs = {}
    for name in ("dqn", "bc"):
        shutil.rmtree(folder / name, ignore_errors=True)  # the lesson owns its run folders
        runs[name] = train(data, name, None if hidden is None else {"hidden": hidden}, steps=steps[name],
                           seeds=seeds, seed=seed, batch_size=64,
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
        "dataset": {"episodes": episodes, "steps": data.num_steps, "seed": seed},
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


def findings(res: dict) -> list[str]:  # part 1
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


def render(result: dict) -> list:
    """Rich renderables for the terminal."""
    from rich.table import Table
    from rich.text import Text

    items = []
    if "two_state" in result:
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
        items += [t, Text(f"dataset: {res['dataset']['episodes']} episodes, {res['dataset']['steps']} "
                          f"steps; {counts}"), *[Text("• " + line) for line in res["findings"]]]
    if "cartpole" in result:
        cp = result["cartpole"]
        t = Table(title=f"CartPole-v1 on {cp['dataset']} ({cp['config']['train_steps']} updates, "
                        f"{cp['config']['seeds']} seeds; value bound {cp['value_bound']:.0f})")
        for col in ("method", "return", "final q_data", "final q_ood", "divergence alarm"):
            t.add_column(col)
        rows = [*cp["methods"].items(), ("dqn online", cp["online_dqn"])]
        for name, m in rows:
            alarm = m.get("alarm_steps")
            t.add_row(name, f"{m['return_mean']:.1f} ± {m['return_std']:.1f}",
                      f"{np.mean(m['final_q_data']):.3g}" if "final_q_data" in m else "—",
                      f"{np.mean(m['final_q_ood']):.3g}" if "final_q_ood" in m else "—",
                      "—" if alarm is None else f"{sum(a is not None for a in alarm)}/{len(alarm)} seeds")
        items += [t, *[Text("• " + line) for line in cp["findings"]]]
    return items


# ---------------------------------------------------------------------- part 2: CartPole


def cartpole(folder: Path, mode: Mode, *, seeds: int | None, seed: int, progress: bool) -> dict:
    """Naive dqn vs bc, bcq, cql, iql on a low-coverage CartPole dataset; dqn online; sizes."""
    from tether.data import load_any
    from tether.online import train_online
    from tether.rollouts import evaluate

    n_seeds = seeds or mode.seeds
    data = load_any(CARTPOLE_DATASET)
    gamma = dataset_gamma(data)
    bound = float(data.rewards.max()) / (1.0 - gamma)
    eval_seed = 1_000_000  # evaluation episodes start from states the dataset's episodes did not

    def offline(name: str, ds, n: int, out: Path) -> dict:
        shutil.rmtree(out, ignore_errors=True)
        r = train(ds, name, CARTPOLE_CONFIG, steps=mode.steps, seeds=n, seed=seed, batch_size=256,
                  chunk_size=1000, checkpoint_every=mode.steps, out=out, progress=progress)
        ev = evaluate(r, "CartPole-v1", episodes=mode.eval_episodes, seed=eval_seed)
        ev.save(out)
        return summarize(r, ev.mean.tolist(), str(out))

    methods = {name: offline(name, data, n_seeds, folder / name) for name in CARTPOLE_ALGOS}

    online_run = train_online("CartPole-v1", "dqn", CARTPOLE_CONFIG, steps=mode.online_steps,
                              seeds=n_seeds, seed=seed, progress=progress)
    online_ev = evaluate(online_run, "CartPole-v1", episodes=mode.eval_episodes, seed=eval_seed)
    online = summarize(online_run, online_ev.mean.tolist(), None)

    sizes = []
    for episodes in mode.sizes:
        subset = data.first_episodes(episodes)
        entry = offline("dqn", subset, mode.size_seeds, folder / f"dqn-{episodes}-episodes")
        sizes.append({"episodes": episodes, "steps": subset.num_steps, **entry})

    result = {
        "dataset": CARTPOLE_DATASET,
        "env_id": "CartPole-v1",
        "steps": data.num_steps,
        "episodes": data.num_episodes,
        "gamma": gamma,
        "value_bound": bound,
        "behavior_return": float(data.episode_returns.mean()),
        "config": {**CARTPOLE_CONFIG, "hidden": list(CARTPOLE_CONFIG["hidden"]), "batch_size": 256,
                   "train_steps": mode.steps, "seeds": n_seeds, "eval_episodes": mode.eval_episodes},
        "methods": methods,
        "online_dqn": {"env_steps": mode.online_steps, **online},
        "sizes": sizes,
    }
    result["findings"] = cartpole_findings(result)
    return result


def summarize(run, returns: list[float], path: str | None) -> dict:
    """Per-seed returns, final q_data / q_ood, and their curves over training."""
    seeds = run.seeds
    by_seed = {s: [m for m in run.metrics if m["seed"] == s and "loss" in m] for s in seeds}
    steps = [m["step"] for m in by_seed[seeds[0]]]
    out = {"run": path, "returns": returns, "return_mean": float(np.mean(returns)),
           "return_std": float(np.std(returns)), "curves": {"step": steps}}
    for key in ("q_data", "q_ood"):
        if key in by_seed[seeds[0]][-1]:
            out[f"final_{key}"] = [by_seed[s][-1][key] for s in seeds]
            out["curves"][key] = [[m[key] for m in by_seed[s]] for s in seeds]
    if run.diagnostics is not None and "q_above_bound" in by_seed[seeds[0]][-1]:
        alarm = run.diagnostics["alarm"]
        out["alarm_steps"] = [(alarm.get(str(s)) or {}).get("step") for s in seeds]
    return out


def cartpole_findings(res: dict) -> list[str]:
    """Each claim of the lesson checked against the numbers; where it fails, the line says so."""
    bound, m = res["value_bound"], res["methods"]
    dqn, bc = m["dqn"], m["bc"]
    n = len(dqn["returns"])
    above = sum(q > bound for q in dqn["final_q_ood"])
    worse = sum(r < bc["return_mean"] for r in dqn["returns"])
    lines = [
        f"Data: {res['dataset']}, {res['steps']} steps of a near-deterministic expert "
        f"(behaviour return {res['behavior_return']:.1f}); value bound r_max/(1−γ) = {bound:.0f}.",
        f"Naive dqn: q_ood ends above the value bound in {above} of {n} seeds (final q_ood "
        f"{_range(dqn['final_q_ood'])}, q_data {_range(dqn['final_q_data'])}); its return "
        f"{dqn['return_mean']:.1f} ± {dqn['return_std']:.1f} is below bc's "
        f"{bc['return_mean']:.1f} in {worse} of {n} seeds.",
    ]
    if above < n and worse < n:
        lines.append("The naive failure did not show in every seed here: see the per-seed numbers.")
    fired = {name: sum(a is not None for a in r.get("alarm_steps", [])) for name, r in m.items()}
    steps_fired = [a for a in dqn.get("alarm_steps", []) if a is not None]
    quiet = [name for name in m if name != "dqn" and "alarm_steps" in m[name] and not fired[name]]
    lines.append(
        f"Divergence alarm: it fired for naive dqn in {fired.get('dqn', 0)} of {n} seeds"
        + (f" (at update {min(steps_fired):,} to {max(steps_fired):,})" if steps_fired else "")
        + (f"; for none of {', '.join(quiet)}" if quiet else "")
        + "".join(f"; for {name} in {fired[name]} seeds" for name in m if name != "dqn" and fired[name])
        + "."
    )
    for name in ("bcq", "cql", "iql"):
        r = m[name]
        verdict = "at least" if r["return_mean"] >= bc["return_mean"] - bc["return_std"] else "below"
        lines.append(
            f"{name}: return {r['return_mean']:.1f} ± {r['return_std']:.1f} ({verdict} bc's within one "
            f"std); final q_ood {_range(r['final_q_ood'])}, "
            f"{'inside' if max(r['final_q_ood']) <= bound else 'outside'} the value bound."
        )
    on = res["online_dqn"]
    peak = max(max(c) for c in on["curves"]["q_ood"])
    lines.append(
        f"Off-policy is not offline: the same dqn trained online with ε-greedy exploration for "
        f"{on['env_steps']} steps peaks at q_ood {peak:.1f} "
        f"({'within' if peak <= bound else 'ABOVE'} the bound {bound:.0f}) and returns "
        f"{on['return_mean']:.1f} ± {on['return_std']:.1f}."
    )
    size_bits = [
        f"{s['steps']} steps: {sum(q > bound for q in s['final_q_ood'])}/{len(s['returns'])} seeds above "
        f"the bound, return {s['return_mean']:.1f}" for s in res["sizes"]
    ]
    persists = all(s["return_mean"] < bc["return_mean"] for s in res["sizes"])
    lines.append(
        "A large dataset does not solve it: " + "; ".join(size_bits) + "."
        + ("" if persists else " At some size dqn's return reached bc's: the claim does not hold there.")
    )
    return lines


def _range(values: list[float]) -> str:
    lo, hi = min(values), max(values)
    return f"{lo:.3g}" if np.isclose(lo, hi) else f"{lo:.3g} to {hi:.3g}"
