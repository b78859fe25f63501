"""`tether finetune`: a fit's recommendation continued online, the online budget released in
gated stages, on tabular data (policies planned from counts; engine runs are not fine-tuned here).

Stage 1 deploys what the fit recommended. The episodes are kept in two pools that never mix: the
planning pool (the fit's training and selection parts, and PLAN_SHARE of each stage's online
episodes) and the held-out pool (the fit's test part and the rest of the online ones), on which
no deployed policy was ever planned. Before each later stage, Π_b-SPIBB (tether.algos.spibb) is
planned again on the planning pool, with the deployed policy as its baseline; it replaces the
deployed policy only when its paired gain over that policy, on the held-out pool, has an interval
above 0 (the count model of tether.ope.model, the planning pool's counts standing in for pairs the
held-out one lacks). A stage acts in blocks of episodes; after each block, if a policy new in
this stage realises a mean return below the previous policy's lower bound by more than the
margin, the stage stops it and restores the previous policy for the rest of its episodes.

Every block's episodes are written atomically before anything depends on them, so a run killed at
any point resumes with every episode it collected; the same seed gives the same stages. With
`scratch`, the same budget is spent again by the same re-planning from no log (uniform actions
first, no gate, since there is nothing to protect), for the regret against learning online from
scratch. Where tether knows the environment's exact values (ICU-Sepsis), each policy's true value
is shown beside its estimate.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tether.atomic import atomic_write
from tether.data.dataset import Dataset, fingerprint, load_file
from tether.data.summary import mean_interval
from tether.domains import ROLLBACK_MARGIN_SHARE
from tether.errors import ConfigError

STATE_FILE, REPORT_FILE = "finetune.json", "report.html"
PLAN_SHARE = 0.6  # of each stage's online episodes: to the planning pool; the rest to the held-out one
DEFAULT_N_WEDGE = 10.0  # N∧ of the re-planning where the fit deployed no SPIBB table to take it from
START = "the fit's recommendation"
VERSION = 1


@dataclass
class Finetune:
    """What `tether.finetune` returns: each stage of each track ("tether", and "scratch" where
    asked for) and the summary (dip, regrets, the final policy)."""

    tracks: dict  # track -> list of stage records
    summary: dict
    out: Path
    report: Path | None = None

    @property
    def stages(self) -> list[dict]:
        return self.tracks["tether"]

    def to_dict(self) -> dict:
        return {"tracks": self.tracks, "summary": self.summary,
                "report": None if self.report is None else self.report.name}


# ---------------------------------------------------------------------- policies as tables


def _table(name: str, observations, probs, options: dict | None = None):
    """A TableCandidate over `observations` [S, d] (nearest row for any other observation)."""
    from tether.ope.behavior import TabularStates
    from tether.pipeline import TableCandidate

    empty = np.zeros(0, np.int64)
    states = TabularStates(empty, empty, np.asarray(observations, np.float32))
    return TableCandidate(name, "spibb", dict(options or {}), states, np.asarray(probs, np.float64))


def _load_table(path: Path, name: str):
    from tether.export_loader import Policy

    p = Policy(path)
    return _table(name, p.arrays["table.observations"], p.arrays["table.probabilities"], p.meta.get("options"))


def _probs_at(policy, observations: np.ndarray) -> np.ndarray:
    return policy.probs[policy.state_of(np.asarray(observations, np.float32))]


def start_policy(fit_dir: Path, log: Dataset) -> tuple[object, dict]:
    """The policy the fit in fit_dir recommends, as a table over the log's states, and what the fit
    said of it: {decision, policy, value, lower, upper, behavior_lower, n_wedge}."""
    from tether.export_loader import Policy
    from tether.pipeline import DECISION_FILE, count_plan

    decision = json.loads((fit_dir / DECISION_FILE).read_text())
    found = count_plan(log)
    if found is None:
        raise ConfigError(f"{log.origin} is not tabular (too many distinct observations): finetune "
                          "re-plans from counts, on tabular data only")
    tab, _, _, pi_b = found
    chosen = decision.get("chosen") or {}
    behavior = decision["behavior"]
    info = {"decision": decision["decision"], "behavior_value": behavior["value"],
            "behavior_lower": behavior["lower"], "n_wedge": DEFAULT_N_WEDGE}
    if decision["decision"] == "behavior":
        policy = _table("behaviour", tab.observations, pi_b)
        return policy, {**info, "policy": "the behaviour (its counts' estimate)", "value": behavior["value"],
                        "lower": behavior["lower"], "upper": behavior["upper"]}
    exported = fit_dir / "policy.npz"
    if not exported.is_file():
        raise ConfigError(f"{fit_dir} decided {decision['decision']} but holds no policy.npz")
    loaded = Policy(exported)
    if loaded.meta["rule"] == "table":
        policy = _load_table(exported, chosen.get("policy", "fit"))
        info["n_wedge"] = float((chosen.get("options") or {}).get("n_wedge", DEFAULT_N_WEDGE))
    else:  # BC or an engine policy: its actions at the log's states, as a table
        out = loaded(tab.observations)
        probs = out.get("probabilities")
        if probs is None:
            probs = np.eye(log.action_space.n)[np.asarray(out["action"], np.int64)]
        policy = _table(chosen.get("policy", "fit"), tab.observations, probs)
    return policy, {**info, "policy": chosen.get("policy", "fit"), "value": chosen.get("value"),
                    "lower": chosen.get("lower"), "upper": chosen.get("upper")}


def uniform_policy(log: Dataset):
    n = log.action_space.n
    return _table("uniform", np.zeros((1, log.obs_dim), np.float32), np.full((1, n), 1.0 / n))


# ---------------------------------------------------------------------- one stage's steps


def plan(data: Dataset, baseline, n_wedge: float, name: str):
    """Π_b-SPIBB in the count MDP of `data`, `baseline` (a table) copied where a pair was seen
    fewer than n_wedge times; None where planning fails."""
    from tether.algos import spibb
    from tether.pipeline import TableCandidate, count_plan

    found = count_plan(data)
    if found is None:
        return None
    tab, mdp, n_sa, _ = found

    try:
        solved = spibb.spibb(mdp, _probs_at(baseline, tab.observations), n_sa, spibb.SPIBBConfig(n_wedge=n_wedge))
    except (np.linalg.LinAlgError, RuntimeError):
        return None
    return TableCandidate(name, "spibb", {"n_wedge": n_wedge}, tab, solved.pi)


def gate(part: Dataset, held: Dataset, deployed, n_wedge: float, name: str, *, bootstrap: int,
         confidence: float, seed: int) -> tuple[object | None, dict]:
    """Plan a candidate on `part` and weigh it against the deployed policy on `held`, which
    neither was planned on: (the candidate where its paired gain's interval lies above 0, else
    None; the record of the gate)."""
    from tether.ope.core import OPEError, paired_gain
    from tether.ope.model import estimate_many

    record = {"planned_on": part.num_episodes, "decided_on": held.num_episodes, "candidate": name}
    candidate = plan(part, deployed, n_wedge, name)
    if candidate is None:
        return None, {**record, "decision": "keep", "why": "planning in the count model failed"}
    try:
        cand_e, dep_e = estimate_many([candidate.ope_policy(), deployed.ope_policy()], held, bootstrap=bootstrap,
                                      confidence=confidence, seed=seed, fallback=part, unseen="worst")
    except OPEError as e:
        return None, {**record, "decision": "keep", "why": f"no estimate: {e}"}
    record.update(value=cand_e.value, lower=cand_e.lower, upper=cand_e.upper, deployed_value=dep_e.value,
                  deployed_lower=dep_e.lower, deployed_upper=dep_e.upper)
    gain = paired_gain(cand_e, dep_e, confidence)
    if gain is None:
        return None, {**record, "decision": "keep", "why": "no paired resamples to weigh the gain by"}
    record.update(gain=gain[0], gain_lower=gain[1], gain_upper=gain[2])
    ok = gain[1] > 0
    record["decision"] = "deploy" if ok else "keep"
    record["why"] = (f"gain over the deployed policy {gain[0]:+.4g} [{gain[1]:+.4g}, {gain[2]:+.4g}] at "
                     f"{100 * confidence:g}%" + ("" if ok else ": not above 0"))
    return (candidate if ok else None), record


def collect(env_id: str, policy, episodes: int, seed: int) -> Dataset:
    """`episodes` whole episodes of the table `policy` in env_id (env seeds seed, seed + 1, ...),
    with the probability of each action taken as behavior_probs."""
    from tether.envs.collect import rollouts

    cum = np.cumsum(policy.probs, axis=1)

    def act(obs, rng):
        s = policy.state_of(obs[None])[0]
        a = int(min(np.searchsorted(cum[s], rng.random() * cum[s, -1], side="right"), len(cum[s]) - 1))
        return a, float(policy.probs[s, a])

    return rollouts(env_id, act, episodes=episodes, seed=seed, progress=False)


def act_stage(files: list[Path], sizes: list[int], env_id: str, policy, seed: int, gamma: float,
              floor: float | None, restore) -> tuple[list[Dataset], object, int | None]:
    """A stage's blocks of episodes (sizes[j] each, env seeds from `seed` on), each read from
    files[j] where a run stopped after writing it, else collected and written there. After each
    block, if `floor` is given and the stage's realised mean has fallen below it, restore() is
    the policy for the rest: (the blocks, the policy acting at the end, the episodes before the
    rollback or None)."""
    parts, acting, stop = [], policy, None
    for file, n in zip(files, sizes, strict=True):
        if file.is_file():  # collected before a stop: kept, never collected again
            block = load_file(file)
        else:
            block = collect(env_id, acting, n, seed)
            block.save(file)
        seed += n
        parts.append(block)
        so_far = np.concatenate([b.discounted_returns(gamma) for b in parts])
        if floor is not None and stop is None and so_far.mean() < floor:
            stop, acting = len(so_far), restore()
    return parts, acting, stop


def check_env(env_id: str, log: Dataset) -> None:
    """Refuse an environment whose spaces are not the log's, before any episode."""
    import gymnasium as gym

    from tether.data.spaces import space_from_gymnasium
    from tether.extras import require_env

    require_env(env_id)
    try:
        env = gym.make(env_id)
    except gym.error.Error as e:
        raise ConfigError(f"--env {env_id}: cannot make the environment ({e})") from None
    try:
        space = space_from_gymnasium(env.action_space)
        shape = env.observation_space.shape
    finally:
        env.close()
    if space != log.action_space or shape != (log.obs_dim,):
        raise ConfigError(f"--env {env_id} has actions {space.to_dict()} and observations of shape {shape}; "
                          f"{log.origin} has actions {log.action_space.to_dict()} and {log.obs_dim} "
                          "observation values")


def _sizes(total: int, parts: int) -> list[int]:
    return [total // parts + (1 if i < total % parts else 0) for i in range(parts)]


# ---------------------------------------------------------------------- the whole job


def finetune(fit_dir, env: str, budget: int, *, stages: int = 4, blocks: int = 5, out=None,
             resume: bool = False, seed: int = 0, margin: float | None = None, data=None,
             n_wedge: float | None = None, bootstrap: int = 200, confidence: float | None = None,
             scratch: bool = True, quiet: bool = False) -> Finetune:
    """Continue the fit in `fit_dir` online in `env` (a gymnasium id whose spaces are the log's)
    for `budget` episodes in `stages` stages of `blocks` blocks; see the module's docstring.
    `data` the log (default: what decision.json names); `margin` in units of return (default
    ROLLBACK_MARGIN_SHARE of the log's range of returns); `n_wedge` the re-planning's N∧ (default: the
    fit's SPIBB table's, else DEFAULT_N_WEDGE); `out` (default: finetune-<fit folder>)."""
    from tether.data.registry import load_any
    from tether.domains import argument, arguments
    from tether.ope.core import DEFAULT_CONFIDENCE, dataset_gamma

    fit_dir = Path(fit_dir)
    budget, stages, blocks, seed, margin, n_wedge, bootstrap = arguments(
        budget_episodes=budget, stages=stages, blocks=blocks, seed=seed, rollback_margin=margin,
        n_wedge=n_wedge, gate_bootstrap=bootstrap).values()
    confidence = argument("confidence", DEFAULT_CONFIDENCE if confidence is None else confidence)
    if stages * blocks > budget:
        raise ConfigError(f"budget {budget} is fewer episodes than stages × blocks ({stages} × {blocks}): "
                          "every block needs at least one")
    from tether.pipeline import DECISION_FILE

    decided = fit_dir / DECISION_FILE
    if not decided.is_file():
        raise ConfigError(f"{fit_dir} holds no {DECISION_FILE}: finetune continues a finished `tether fit`")
    if data is None:
        data = json.loads(decided.read_text()).get("data")
        if data is None:
            raise ConfigError(f"{decided} names no data it can read again (fit was given a Dataset or a "
                              "mapped table): pass --data")
    log = data if isinstance(data, Dataset) else load_any(data)
    start, said = start_policy(fit_dir, log)
    held_out = fit_pools(fit_dir, log)
    check_env(env, log)
    gamma = dataset_gamma(log, None)
    returns = log.discounted_returns(gamma)
    margin = ROLLBACK_MARGIN_SHARE * float(returns.max() - returns.min()) if margin is None else margin
    n_wedge = said["n_wedge"] if n_wedge is None else n_wedge

    folder = Path(out) if out is not None else Path(f"finetune-{fit_dir.resolve().name}")
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"--out {folder} is a file, not a folder")
    settings = {"version": VERSION, "fit": str(fit_dir.resolve()), "data_sha256": fingerprint(log), "env": env,
                "budget": budget, "stages": stages, "blocks": blocks, "seed": seed, "margin": margin,
                "n_wedge": n_wedge, "bootstrap": bootstrap, "confidence": confidence, "scratch": bool(scratch)}
    state_path = folder / STATE_FILE
    if folder.exists() and any(folder.iterdir()):
        if not resume:
            raise ConfigError(f"{folder} already holds files; pass --resume to continue that finetune, or "
                              "choose another --out")
        before = json.loads(state_path.read_text()) if state_path.is_file() else {}
        if before.get("settings") != settings:
            differ = sorted(k for k in settings if (before.get("settings") or {}).get(k) != settings[k])
            raise ConfigError(f"{folder} holds a finetune with other settings ({', '.join(differ)}); "
                              "choose another --out")
        record = before
    else:
        record = {"settings": settings, "start": said, "tracks": {}}
    (folder / "episodes").mkdir(parents=True, exist_ok=True)
    (folder / "policies").mkdir(exist_ok=True)
    t0 = time.perf_counter()

    def say(text: str) -> None:
        if not quiet:
            print(f"tether finetune [{time.perf_counter() - t0:6.1f} s] {text}", file=sys.stderr, flush=True)

    def save() -> None:
        atomic_write(state_path, json.dumps(record, indent=1).encode())

    from tether.envs.collect import seed_of
    from tether.pipeline import simulator_truth

    truth = simulator_truth(log)
    true_of = (lambda p: float(truth(p)[0])) if truth is not None else (lambda p: None)
    if truth is not None:
        record["start"]["behavior_true"] = truth(None)
    save()
    tracks = ["tether"] + (["scratch"] if scratch else [])
    for track in tracks:
        rows = record["tracks"].setdefault(track, [])
        deployed = start if track == "tether" else uniform_policy(log)
        # tether: (planning pool, held-out pool); scratch: (every online episode, None)
        pools = held_out if track == "tether" else (None, None)
        previous, previous_lower = None, None
        env_seed = seed_of(f"tether finetune {track} {seed}")
        for k, n_stage in enumerate(_sizes(budget, stages), start=1):
            if len(rows) < k:
                rows.append({"stage": k})
            row = rows[k - 1]
            new = False
            if k == 1:
                row.setdefault("gate", {"decision": "start", "why": START if track == "tether" else "no data: uniform"})
                if track == "tether" and said["decision"] != "behavior":
                    new, previous, previous_lower = True, None, said["behavior_lower"]
            else:
                file = folder / "policies" / f"{track}-stage{k}.npz"
                name = f"spibb-stage{k}" + ("-scratch" if track == "scratch" else "")
                if "gate" not in row:
                    if track == "tether":
                        found, row["gate"] = gate(*pools, deployed, n_wedge, name, bootstrap=bootstrap,
                                                  confidence=confidence, seed=seed * 1_000 + k)
                    else:  # from scratch: plan on everything gathered, nothing to protect
                        found = plan(pools[0], deployed, n_wedge, name)
                        row["gate"] = {"decision": "deploy" if found is not None else "keep",
                                       "why": "from scratch: planned on every online episode, no gate"}
                    if found is not None:
                        found.export(file)
                    save()
                if row["gate"]["decision"] == "deploy":
                    candidate = _load_table(file, name)
                    if track == "tether":
                        new, previous, previous_lower = True, deployed, row["gate"]["deployed_lower"]
                    deployed = candidate
                say(f"{track} stage {k}/{stages}: {row['gate']['decision']} ({row['gate']['why']})")
            row["policy"] = deployed.name
            row["true_value"] = true_of(deployed)
            floor = previous_lower - margin if new and previous_lower is not None else None
            files = [folder / "episodes" / f"{track}-stage{k:02d}-block{j:02d}.parquet"
                     for j in range(1, blocks + 1)]
            parts, acting, stop = act_stage(files, _sizes(n_stage, blocks), env, deployed, env_seed, gamma, floor,
                                            lambda prev=previous: prev if prev is not None else start_behaviour(log))
            env_seed += n_stage
            stage_returns = np.concatenate([b.discounted_returns(gamma) for b in parts])
            if stop is not None:
                say(f"{track} stage {k}: realised {stage_returns[:stop].mean():.4g} after {stop} episodes fell below "
                    f"the previous policy's lower bound {previous_lower:.4g} by more than {margin:.4g}: "
                    f"{acting.name} restored")
            mean, lo, hi = mean_interval(stage_returns)
            row.update(episodes=int(len(stage_returns)), realised=mean, realised_lower=lo, realised_upper=hi,
                       rolled_back_after=stop, deployed_after=acting.name,
                       true_value_after=true_of(acting))
            deployed = acting
            pools = grow(pools, Dataset.concatenate(parts, metadata=log.metadata, origin="online episodes"),
                         split=track == "tether", seed=seed * 1_000 + k)
            save()
            say(f"{track} stage {k}/{stages}: {len(stage_returns)} episodes of {row['policy']}, realised "
                f"{mean:.4g} [{lo:.4g}, {hi:.4g}]" + (f", rolled back after {stop}" if stop else ""))
    record["summary"] = summarise(record, said, true_of(start))
    save()
    result = Finetune(record["tracks"], record["summary"], folder)
    result.report = write_report(result, record, log)
    return result


def fit_pools(fit_dir: Path, log: Dataset) -> tuple[Dataset, Dataset]:
    """The log's episodes the fit planned on (its training and selection parts) and those it held
    out (its test part), from its split.json; the log must be the data that fit was given."""
    from tether.pipeline import SPLIT_FILE

    path = fit_dir / SPLIT_FILE
    if not path.is_file():
        raise ConfigError(f"{fit_dir} holds no {SPLIT_FILE}: finetune continues a finished `tether fit`")
    split = json.loads(path.read_text())
    if split.get("dataset_sha256") != fingerprint(log):
        raise ConfigError(f"{log.origin} is not the data the fit in {fit_dir} was given (its {SPLIT_FILE} "
                          "names another dataset's digest)")
    planned = np.sort(np.concatenate([split["train"], split["select"]])).astype(np.int64)
    return (log.select_episodes(planned, origin=f"{log.origin} (the fit's training and selection parts)"),
            log.select_episodes(np.asarray(split["test"], np.int64), origin=f"{log.origin} (the fit's test part)"))


def grow(pools: tuple, online: Dataset, *, split: bool, seed: int) -> tuple:
    """The pools with a stage's online episodes: PLAN_SHARE of them (shuffled by seed) to the
    planning pool and the rest to the held-out one, or (split False) all to the first."""
    def add(pool, extra):
        return extra if pool is None else Dataset.concatenate([pool, extra], metadata=pool.metadata,
                                                                origin=pool.origin)
    if not split:
        return add(pools[0], online), pools[1]
    order = np.random.default_rng(seed).permutation(online.num_episodes)
    n = int(round(PLAN_SHARE * len(order)))
    return (add(pools[0], online.select_episodes(np.sort(order[:n]))),
            add(pools[1], online.select_episodes(np.sort(order[n:]))))


def start_behaviour(log: Dataset):
    """The behaviour, as its counts estimate over the log's states: what a rollback restores when
    the fit's recommendation itself fails in stage 1."""
    from tether.pipeline import count_plan

    tab, _, _, pi_b = count_plan(log)
    return _table("behaviour", tab.observations, pi_b)


def summarise(record: dict, said: dict, start_true: float | None) -> dict:
    """The dip, the regrets and the final policy, from the tracks' stage records."""
    rows = record["tracks"]["tether"]
    start_value = start_true if start_true is not None else said["value"]
    n = np.array([r["episodes"] for r in rows], np.float64)
    realised = np.array([r["realised"] for r in rows])
    out = {"start": said["policy"], "start_value": start_value,
           "value_is": "true (simulator)" if start_true is not None else "the fit's estimate",
           "final": rows[-1]["deployed_after"], "final_true_value": rows[-1].get("true_value_after"),
           "episodes": int(n.sum()), "rollbacks": sum(r["rolled_back_after"] is not None for r in rows),
           "deployed": sum(r["gate"]["decision"] == "deploy" for r in rows),
           "dip": max(0.0, float(start_value - realised.min())) if start_value is not None else None,
           "regret_vs_start": float(start_value * n.sum() - (realised * n).sum()) if start_value is not None else None}
    if start_true is not None:
        trues = [r["true_value"] for r in rows] + [r["true_value_after"] for r in rows]
        out["true_dip"] = max(0.0, start_true - min(trues))
        behaviour = record["start"]["behavior_true"]
        out["stages_below_behaviour"] = sum(r["true_value"] < behaviour for r in rows if deployed_new(r, said))
    scratch = record["tracks"].get("scratch")
    if scratch:
        s_n = np.array([r["episodes"] for r in scratch], np.float64)
        s_r = np.array([r["realised"] for r in scratch])
        out["scratch_final"] = scratch[-1]["deployed_after"]
        out["scratch_final_true_value"] = scratch[-1].get("true_value_after")
        out["regret_vs_scratch"] = float((s_r * s_n).sum() - (realised * n).sum())
    return out


def deployed_new(row: dict, said: dict) -> bool:
    """Whether a stage put a policy in place that was not acting before it: a gate's deploy, or
    stage 1 of a fit that deployed (not one that kept the behaviour)."""
    return row["gate"]["decision"] == "deploy" or (row["gate"]["decision"] == "start" and said["decision"] != "behavior")


def write_report(result: Finetune, record: dict, log: Dataset) -> Path:
    from tether.report.document import Document

    s, said = result.summary, record["start"]
    simulator = s["value_is"].startswith("true")
    doc = Document(f"tether finetune: {log.origin} in {record['settings']['env']}")
    kind = "no" if s["rollbacks"] else "yes"
    doc.verdict(f"{len(result.stages)} stages, {s['episodes']:,} online episodes: {s['deployed']} new "
                f"policies deployed, {s['rollbacks']} rolled back; the policy deployed at the end is "
                f"{s['final']}" + (f" (true value {s['final_true_value']:.4g}, simulator)" if simulator else "")
                + ".", kind)
    fmt = lambda x: "—" if x is None else f"{x:.4g}"  # noqa: E731
    lines = [f"Start: {said['policy']} ({said['decision']}), value {fmt(s['start_value'])} ({s['value_is']}).",
             f"Dip (how far below the start a stage's realised mean fell): {fmt(s['dip'])}.",
             f"Cumulative regret against the start over the online episodes: {fmt(s['regret_vs_start'])} "
             "(negative: more return than the start would have earned)."]
    if s.get("regret_vs_scratch") is not None:
        lines.append(f"Cumulative regret against learning from scratch with the same budget: "
                     f"{fmt(s['regret_vs_scratch'])} (positive: scratch earned more).")
    if simulator:
        lines.append(f"Simulator: true values are exact; the lowest true value deployed was "
                     f"{fmt(s['start_value'] - s['true_dip'])}.")
    doc.bullets(lines)
    st = record["settings"]
    doc.para(f"Seed {st['seed']}; {st['stages']} stages of {st['blocks']} blocks; margin {st['margin']:.4g}; "
             f"re-planned with Π_b-SPIBB N∧ = {st['n_wedge']:g} on the planning pool (the fit's training and "
             f"selection parts, {100 * PLAN_SHARE:g}% of each stage's online episodes), gated on the held-out "
             f"pool (the fit's test part, the other online episodes) at {100 * st['confidence']:g}% (count "
             f"model, {st['bootstrap']} resamples).")
    for track, rows in result.tracks.items():
        doc.heading("Stages" if track == "tether" else "From scratch, the same budget")
        header = ["stage", "gate", "policy", "episodes", "realised [95%]", "rolled back after"] + (
            ["true value (simulator)"] if simulator else [])
        table = [[r["stage"], f"{r['gate']['decision']}: {r['gate']['why']}", r["policy"], r["episodes"],
                  f"{fmt(r['realised'])} [{fmt(r['realised_lower'])}, {fmt(r['realised_upper'])}]",
                  r["rolled_back_after"] or "—"] + ([fmt(r["true_value"])] if simulator else []) for r in rows]
        doc.table(header, table)
    doc.figure("stages.png", _stages_figure(result.tracks, simulator),
               "realised mean return per stage with its 95% interval" + (" (solid) and the true value of the "
                                                                          "policy deployed (dashed)" if simulator else ""))
    path = result.out / REPORT_FILE
    doc.write(path)
    return path


def _stages_figure(tracks: dict, simulator: bool):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    for (track, rows), color in zip(tracks.items(), ("#1f77b4", "#ff7f0e"), strict=False):
        x = [r["stage"] for r in rows]
        y = np.array([r["realised"] for r in rows])
        err = np.array([[r["realised"] - r["realised_lower"] for r in rows],
                        [r["realised_upper"] - r["realised"] for r in rows]])
        ax.errorbar(x, y, yerr=np.nan_to_num(err), color=color, marker="o", capsize=3, label=f"{track}: realised")
        if simulator:
            ax.plot(x, [r["true_value"] for r in rows], color=color, ls="--", label=f"{track}: true value")
    ax.set_xlabel("stage")
    ax.set_ylabel("return")
    ax.set_xticks([r["stage"] for r in tracks["tether"]])
    ax.legend(fontsize=7)
    return fig
