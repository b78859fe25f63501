"""`tether fit`: from a log to a decision. Audit the data, split its episodes, train behavioural
cloning and the offline-RL candidates on one part, choose among them by off-policy estimates on
a second, and decide on a third that nothing was trained or chosen on:

- **deploy** the chosen offline-RL candidate when it beats both the behaviour's observed value and
  BC's estimate with 95 % confidence: the one-sided lower bound of its paired gain over each is
  above 0;
- **use BC** when no offline-RL candidate does that but BC beats the behaviour so;
- **keep the behaviour** policy otherwise.

On tabular data the candidates include Π_b-SPIBB planned from the training part's counts, and
a table estimated to gain is the offline-RL finalist, the one the selection part alone supports
best (finalist, pessimistic_values). The deciding estimator is one calibrated for the data's
kind (tether.ope.calibration). The folder it writes holds decision.json, report.html (and its
markdown twin), the candidates' run folders, split.json, and the chosen policy as policy.npz
(and policy.onnx where the onnx extra is installed). `resume=True` reuses every candidate that
finished and continues the rest.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tether.atomic import atomic_write
from tether.data.dataset import Dataset, fingerprint
from tether.errors import ConfigError, DatasetError

DECISIONS = ("deploy", "bc", "behavior")
SPLIT = (0.7, 0.1, 0.2)  # train, select, test: shares of the episodes (docs/fit.md says why these)
MIN_EPISODES = 30  # below this the evaluation parts are too small to decide anything
DECISION_FILE, SPLIT_FILE, REPORT_FILE = "decision.json", "split.json", "report.html"
TRAIN_FILE = "train-part.parquet"  # the training part as a file, for candidates trained on Ray
# On tabular data fit decides with the count model, its training part's counts standing in for the
# pairs a held-out part never shows (tether.ope.model): importance weights of policies that act
# greedily over many steps are too thin there (on ICU-Sepsis's 4,000 test episodes of log seed 0,
# WDR's 95% intervals of the SPIBB policies were 0.10 to 0.21 wide, the count model's 0.04 to 0.08)
FIT_PREFERENCE = {"tabular": "model"}


@dataclass(frozen=True)
class Budget:
    """How much a fit spends: updates and seeds per candidate, the grid of each algorithm's
    conservative knob, and the OPE's effort."""

    steps: int
    seeds: int
    grid: dict  # kind -> list of (algorithm, options)
    fqe_steps: int
    bootstrap: int
    batch_size: int = 256
    hidden: tuple[int, ...] = (128, 128)


def _grid(cql_alpha, iql_expectile, td3bc_alpha, n_wedge, min_prob) -> dict:
    return {
        "discrete": [("bc", {})] + [("cql", {"alpha": a}) for a in cql_alpha]
                    + [("iql", {"expectile": t}) for t in iql_expectile],
        "continuous": [("bc", {})] + [("td3bc", {"alpha": a}) for a in td3bc_alpha]
                      + [("iql", {"expectile": t}) for t in iql_expectile],
        "tabular": [("spibb", {"n_wedge": n}) for n in n_wedge],  # planned from counts, no training
        "features": [("spibb", {"min_prob": p}) for p in min_prob],  # SPIBB-DQN, where no counts exist
    }


BUDGETS = {
    "quick": Budget(steps=2_000, seeds=2, grid=_grid((1.0,), (0.7,), (2.5,), (10,), (0.1,)), fqe_steps=2_000,
                    bootstrap=200, hidden=(64, 64)),
    "standard": Budget(steps=8_000, seeds=3, grid=_grid((0.3, 1.0, 3.0), (0.7, 0.9), (1.0, 2.5, 5.0), (5, 10, 20),
                                                        (0.05, 0.1, 0.2)),
                       fqe_steps=6_000, bootstrap=400),
    "thorough": Budget(steps=30_000, seeds=5, grid=_grid((0.1, 0.3, 1.0, 3.0), (0.7, 0.8, 0.9), (1.0, 2.5, 5.0, 10.0),
                                                         (5, 10, 20, 50), (0.02, 0.05, 0.1, 0.2)),
                       fqe_steps=20_000, bootstrap=1000, hidden=(256, 256)),
}


def trained_grid(train: Dataset, budget: Budget, tabular: bool) -> list[tuple[str, dict]]:
    """The engine-trained candidates for the data: the action kind's grid, plus SPIBB-DQN on
    discrete data that is not tabular (tabular data gets the count-based SPIBB instead)."""
    if not train.discrete:
        return list(budget.grid["continuous"])
    return list(budget.grid["discrete"]) + ([] if tabular else list(budget.grid.get("features", [])))


@dataclass
class Fit:
    """What `tether.fit` returns: the decision and everything that justifies it."""

    decision: str  # one of DECISIONS
    reason: str  # one sentence
    policy: object | None  # the chosen seed as a tether.engine.Policy, or a TableCandidate (SPIBB); None: keep the behaviour
    chosen: dict | None  # the chosen candidate's name, algorithm, options, seed and test estimate
    behavior: dict  # the behaviour's observed value on the test part, with its interval
    bc: dict | None  # BC's finalist on the test part
    candidates: list[dict] = field(default_factory=list)  # every candidate's selection-part row
    out: Path | None = None
    report: Path | None = None
    exported: list[Path] = field(default_factory=list)
    split: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    method: str = "wdr"  # the estimator the decision rests on (calibrated for the data's kind)
    data_kind: str = "features"  # tether.ope.calibration.KINDS
    data: str | None = None  # what fit was given, where it can be read again: a name or a file's path

    def to_dict(self) -> dict:
        return {"decision": self.decision, "reason": self.reason, "method": self.method, "data": self.data,
                "data_kind": self.data_kind, "chosen": self.chosen,
                "behavior": self.behavior, "bc": self.bc, "candidates": self.candidates,
                "split": self.split, "warnings": self.warnings,
                "report": None if self.report is None else self.report.name,
                "exported": [p.name for p in self.exported]}


# ---------------------------------------------------------------------- stages


def check_data(ds: Dataset) -> list[str]:
    """Refuse what cannot support any conclusion; return the warnings about what weakens one."""
    if ds.num_episodes < MIN_EPISODES:
        raise DatasetError(f"{ds.origin} has {ds.num_episodes} episodes; tether fit needs at least "
                           f"{MIN_EPISODES} to train on one part and evaluate on two others")
    from tether.ope.core import dataset_gamma

    returns = ds.discounted_returns(dataset_gamma(ds, None))
    if float(returns.max() - returns.min()) == 0.0:
        raise DatasetError(f"every episode of {ds.origin} has the same return ({float(returns[0]):g}): "
                           "no policy can be shown to do better or worse than another")
    from tether.data.audit import audit

    found = audit(ds)
    rare = found.get("rare_actions", [])  # the audit warns once per such action; the report once
    lines = tuple(f"action {a} appears in " for a in rare)
    warnings = [w for w in found["warnings"] if not w.startswith(lines)] if rare else list(found["warnings"])
    if rare:
        from tether.data.audit import RARE_ACTION

        warnings.append(f"{len(rare)} actions appear in under {100 * RARE_ACTION:g}% of steps "
                        f"({', '.join(map(str, rare))}): a policy that chooses them is extrapolating")
    if ds.behavior_probs is None:
        warnings.append("the log has no behaviour probabilities: importance weights use a fitted "
                        "model of the behaviour, whose errors bias them")
    return warnings


def split_episodes(ds: Dataset, seed: int) -> dict[str, np.ndarray]:
    """The episodes shuffled by `seed` and cut into train, select and test parts (SPLIT)."""
    order = np.random.default_rng(seed).permutation(ds.num_episodes)
    n_train = int(round(SPLIT[0] * len(order)))
    n_select = int(round(SPLIT[1] * len(order)))
    return {"train": np.sort(order[:n_train]), "select": np.sort(order[n_train:n_train + n_select]),
            "test": np.sort(order[n_train + n_select:])}


def candidate_name(algo: str, options: dict) -> str:
    return algo + "".join(f"-{k}{v:g}" for k, v in options.items())


def train_candidates(train: Dataset, budget: Budget, folder: Path, seed: int, resume: bool,
                     say, progress: bool, tabular: bool = False,
                     ray: str | None = None) -> list[tuple[str, str, dict, object]]:
    """(name, algorithm, options, Run) of every candidate of the grid for the data's kind, each
    in folder/NAME; with resume, a candidate that finished is loaded instead of trained. Each is
    a tether.trials.Trial: run here one after another, or with `ray` (a cluster, see
    tether.trials.connected) as Ray Tune trials reading the training part from folder/../TRAIN_FILE."""
    from tether import trials
    from tether.engine import Run

    grid = trained_grid(train, budget, tabular)
    done, todo = {}, []
    for i, (algo, options) in enumerate(grid, 1):
        name = candidate_name(algo, options)
        trial = trials.Trial(name, train, algo, {"hidden": budget.hidden, **options}, str(folder / name),
                             steps=budget.steps, seeds=budget.seeds, seed=seed, batch_size=budget.batch_size,
                             chunk_size=min(1000, budget.steps), checkpoint_every=max(1000, budget.steps // 4))
        run = trials.finished(trial) if resume else None
        if run is not None:
            say(f"candidate {i}/{len(grid)} {name}: finished before, reused")
            done[name] = run
        else:
            todo.append((i, trial))
    if ray is None:
        for i, trial in todo:
            say(f"candidate {i}/{len(grid)} {trial.name}: {budget.steps:,} updates × {budget.seeds} seeds")
            done[trial.name] = trials.run_trial(trial, resume=resume, progress=progress)
    elif todo:
        data_file = folder.parent / TRAIN_FILE
        if not data_file.exists():  # the workers read the training part from the shared folder
            train.save(data_file)
        todo = [dataclasses.replace(t, data=str(data_file.resolve()), folder=str(Path(t.folder).resolve()))
                for _, t in todo]
        say(f"training {len(todo)} candidates as Ray Tune trials (--ray {ray})")
        trials.run(todo, ray=ray, storage=folder.parent, resume=resume, say=say)
        for trial in todo:
            done[trial.name] = Run.load(trial.folder)
    return [(candidate_name(a, o), a, o, done[candidate_name(a, o)]) for a, o in grid]


@dataclass
class TableCandidate:
    """A policy over the log's distinct observations, planned from counts (tabular SPIBB): it acts
    by sampling probs[state]; an observation the training part never showed acts as the nearest
    one it did (squared distance, as the exported policy.npz does in export_loader)."""

    name: str
    algo: str
    options: dict
    states: object  # tether.ope.behavior.TabularStates of the training part: the rows of probs
    probs: np.ndarray  # [S, n]
    seeds: tuple = (0,)

    @property
    def observations(self) -> np.ndarray:
        return np.asarray(self.states.observations, np.float32)

    def seed_index(self, seed: int) -> int:
        return 0

    def state_of(self, observations: np.ndarray) -> np.ndarray:
        found = self.states.state_of(observations, missing=-1)
        gone = np.flatnonzero(found < 0)
        if len(gone):
            from tether.export_loader import nearest

            found[gone] = nearest(np.asarray(observations, np.float32)[gone], self.observations)
        return found

    def action_probs(self, observations: np.ndarray) -> np.ndarray:
        """[B, n] the action probabilities at observations [B, d]."""
        return self.ope_policy().action_probs(np.atleast_2d(observations))

    def act(self, observations: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """[B] actions sampled from probs (the policy the estimates are of)."""
        p = self.action_probs(observations)
        u = (rng or np.random.default_rng()).random((len(p), 1))
        return np.minimum((u > np.cumsum(p, axis=1)).sum(axis=1), p.shape[1] - 1)

    def ope_policy(self):
        from tether.ope.core import TabularPolicy

        return TabularPolicy(self.probs, name=self.name, state_of=self.state_of)

    def export(self, path: Path) -> None:
        """policy.npz in the table format tether's NumPy loader reads (export_loader: rule "table")."""
        import io

        meta = {"format": "tether-policy", "version": 1, "rule": "table", "algorithm": self.algo,
                "options": self.options, "obs_dim": int(self.observations.shape[1]),
                "num_actions": int(self.probs.shape[1]), "nets": {}, "stochastic": True}
        buf = io.BytesIO()
        np.savez(buf, meta=np.array(json.dumps(meta)), **{"table.observations": self.observations,
                                                          "table.probabilities": self.probs.astype(np.float32)})
        atomic_write(path, buf.getvalue())


def count_plan(train: Dataset):
    """The count MDP of a tabular dataset for planning: (its TabularStates, the TabularMDP of its
    counts, n(s, a), and π_b with mass only on the actions logged in each state), or None where
    its observations are not tabular."""
    from tether.algos import spibb, tabular
    from tether.ope.behavior import tabular_states
    from tether.ope.core import dataset_gamma

    tab = tabular_states(train) if train.discrete else None
    if tab is None:
        return None
    s_n, n_a = tab.num_states, train.action_space.n
    P, R, n_sa = tabular.count_model(tab.states, train.actions, train.rewards, tab.next_states, s_n, n_a)
    mdp = tabular.TabularMDP(P, R, dataset_gamma(train, None))
    pi_b = spibb.behaviour(tab.states, train.actions, s_n, n_a, train.behavior_probs)
    # only the actions logged in a state: the mass of the others is unknown, and a policy that
    # copies it onto them would act where no evaluation part can price it
    seen = n_sa > 0
    pi_b = np.where(seen.any(axis=1, keepdims=True), np.where(seen, pi_b, 0.0), pi_b)
    pi_b /= pi_b.sum(axis=1, keepdims=True)
    return tab, mdp, n_sa, pi_b


def table_candidates(train: Dataset, budget: Budget, say) -> tuple[list[TableCandidate], list[dict]]:
    """Π_b-SPIBB at each N∧ of the grid, planned in the count MDP of the training part, when its
    observations are tabular (tether.algos.spibb); (candidates, rows of those that failed)."""
    from tether.algos import spibb

    grid = budget.grid.get("tabular", [])
    found = count_plan(train) if grid else None
    if found is None:
        return [], []
    tab, mdp, n_sa, pi_b = found
    out, failed = [], []
    for algo, options in grid:
        name = candidate_name(algo, options)
        try:
            solved = spibb.spibb(mdp, pi_b, n_sa, spibb.SPIBBConfig(**options))
        except (np.linalg.LinAlgError, RuntimeError) as e:  # e.g. γ = 1 and a loop that never ends
            failed.append({"candidate": name, "algo": algo, "options": options,
                           "why": f"out: planning in the count model failed ({e})"})
            continue
        out.append(TableCandidate(name, algo, options, tab, solved.pi))
        say(f"candidate {name}: planned in the count model of {tab.num_states} states ({solved.iterations} evaluations)")
    return out, failed


def calibration_words(kind: str) -> str:
    from tether.ope.calibration import KINDS

    return KINDS[kind]


def choose_method(ds: Dataset, method: str | None, tab=False) -> tuple[str | None, str, str | None]:
    """(the deciding method or None, the data's kind, why none) for fit: the one asked for, which
    must be calibrated for the data's kind, else FIT_PREFERENCE's for the kind where calibrated,
    else the first calibrated (calibration.default_method); `tab` the data's tabular_states where
    already computed."""
    from tether.ope import calibration

    kind = calibration.kind_of(ds, tab)
    if method is not None:
        problem = calibration.refusal(method, kind)
        if problem:
            raise ConfigError(f"--method {method}: {problem}")
        return method, kind, None
    preferred = FIT_PREFERENCE.get(kind)
    found = preferred if preferred and calibration.calibrated(preferred, kind) else calibration.default_method(kind)
    return found, kind, None if found else calibration.refusal("wdr", kind)


def _fired(run) -> list[int]:
    alarm = (run.diagnostics or {}).get("alarm") or {}
    return sorted(int(s) for s, hit in alarm.items() if hit)


def _row(policy_result, method: str, gate_row: dict | None) -> dict:
    e = policy_result.estimates[method]
    out = {"policy": policy_result.name, "method": method, "value": e.value, "lower": e.lower,
           "upper": e.upper}
    fqe = policy_result.estimates.get("fqe")
    if fqe is not None and method != "fqe":
        out["fqe"] = fqe.value
    if gate_row is not None:  # usable: the gate's checks of the data's support passed
        out["usable"] = "cannot support" not in gate_row["why"] and e.lower is not None
        if not out["usable"]:
            out["why"] = gate_row["why"]
    return out


def whole_log_support(ds: Dataset, tab=False):
    """For tabular data, a function part -> the Behavior the part's estimates use: its logged
    probabilities (else the whole log's action frequencies) for the weights, and the whole log's
    action frequencies per state for the support check. Which actions the behaviour takes is a fact
    of the whole log, not of the fifth of it an evaluation part holds: a rarely taken action that
    a part happens to miss is not unsupported. Actions only, no outcome crosses the split. None for
    data that is not tabular (each part then fits its own behaviour model). `tab` the data's
    tabular_states where already computed."""
    from tether.ope.behavior import Behavior, tabular_states

    if tab is False:
        tab = tabular_states(ds) if ds.discrete else None
    if tab is None:
        return None
    counts = np.zeros((tab.num_states, ds.action_space.n))
    np.add.at(counts, (tab.states, ds.actions), 1.0)
    freq = counts / counts.sum(axis=1, keepdims=True)
    def of(part: Dataset) -> Behavior:
        probs = freq[tab.state_of(part.observations)]  # every part's states are the whole log's
        if part.behavior_probs is not None:
            return Behavior(part.behavior_probs.astype(np.float64), "logged", probs, "counts")
        return Behavior(probs[np.arange(part.num_steps), part.actions], "counts", probs, "counts")

    return of


def selection_confidence(candidates: int, confidence: float) -> float:
    """The level of the intervals the finalists are chosen by: Bonferroni over the candidates
    (1 − (1 − confidence)/K, at most 0.999). The largest of K lower bounds at the plain level is
    optimistic, most for the candidates whose estimates vary most; a wider interval for the choice
    favours a candidate whose estimate is precise, as the decision on the test part will need."""
    return min(0.999, 1.0 - (1.0 - confidence) / max(candidates, 1))


def pessimistic_values(policies, part: Dataset, seed: int) -> list[float]:
    """What a SPIBB finalist is chosen by, among the tables estimated to gain on the selection
    part: each policy's count-model value on `part` alone, every pair `part` never shows ending its
    episode at the lowest return the rewards allow, however often the policy reaches one
    (model.estimate_many with no fallback and no limit on the unseen visits). A ranking, not an
    estimate: no interval is drawn. Filled from the training part's counts instead, the pairs a
    table was planned toward are priced by the very counts that planned it, which flatters the
    tables that trust the most pairs."""
    from tether.ope import model

    found = model.estimate_many(policies, part, bootstrap=0, seed=seed, unseen="worst", max_unseen=float("inf"))
    return [e.value if e.value is not None else e.details.get("unsupported_value", float("-inf")) for e in found]


def finalist(rows: list[dict], kind: str) -> int | None:
    """The index of the selection-part row of `kind` (rl, bc) that goes on to the test part, of the
    usable ones: of those with a pessimistic value (the SPIBB tables, where the count model
    decides; pessimistic_values) whose estimated gain over the behaviour is positive, the largest
    pessimistic value; else the surest gain, the largest lower end of the paired gain's 95 %
    interval (else of the estimate's interval at the chooser's level). None when no row of that
    kind is usable."""
    usable = [i for i, r in enumerate(rows) if r["kind"] == kind and r.get("usable")]
    gaining = [i for i in usable if "pessimistic" in rows[i] and (rows[i].get("gain") or 0.0) > 0]
    if gaining:
        return max(gaining, key=lambda i: rows[i]["pessimistic"])
    return max(usable, key=lambda i: rows[i].get("gain_lower_95", rows[i]["lower"]), default=None)


def estimate(policies, names, kinds, part: Dataset, method: str, budget: Budget, seed: int, support=None,
             confidence: float | None = None, fallback: Dataset | None = None, choosing: bool = False):
    """Every policy's estimate on one part of the data, with the gate's checks per candidate and
    its paired gain over the behaviour (gain, gain_lower, gain_upper: the estimate minus the
    observed mean, over the same resampled episodes); `support` a whole_log_support function
    (tabular data); `confidence` of the intervals (default: tether.ope.core.DEFAULT_CONFIDENCE);
    `fallback` the counts the model estimator uses for pairs `part` never shows (a pair neither
    shows counts as the worst value the rewards allow, within model.MAX_UNSEEN_VISITS);
    `choosing` (the selection part, half the budget's resamples): each row also gets
    gain_lower_95, its gain's lower end at 95 %, which the finalists are chosen by where no SPIBB
    table is (finalist); otherwise (the test part) gain_bound, the gain's one-sided lower bound at
    the level (ope.core.paired_bound), which the decision tests."""
    from tether.ope.core import DEFAULT_CONFIDENCE, paired_bound, paired_gain
    from tether.ope.evaluate import evaluate
    from tether.ope.gate import decide

    level = DEFAULT_CONFIDENCE if confidence is None else confidence
    methods = [method] if method == "fqe" else [method, "fqe"]  # FQE's value is shown beside the method's
    ev = evaluate(policies, part, methods, names=names, seed=seed,
                  bootstrap=budget.bootstrap // 2 if choosing else budget.bootstrap,  # they rank; the test decides
                  fqe_steps=budget.fqe_steps, fqe_bootstrap=None if method == "fqe" else 0,
                  behavior="auto" if support is None else support(part), confidence=level,
                  model_fallback=fallback, model_unseen="worst")
    gate = decide(ev, method=method, kinds=kinds, calibrated_only=False)  # fit chose a calibrated method
    rows = [_row(p, method, g) for p, g in zip(ev.policies, gate.candidates, strict=True)]
    for p, row in zip(ev.policies, rows, strict=True):
        gain = paired_gain(p.estimates[method], ev.behavior, level) if row.get("usable") else None
        if gain is not None:
            row.update(gain=gain[0], gain_lower=gain[1], gain_upper=gain[2])
            if choosing:
                row["gain_lower_95"] = (gain[1] if level == DEFAULT_CONFIDENCE else
                                        paired_gain(p.estimates[method], ev.behavior, DEFAULT_CONFIDENCE)[1])
            else:
                row["gain_bound"] = paired_bound(p.estimates[method], ev.behavior, level)
    return ev, rows


def _bound(row: dict, key: str) -> float | None:
    """A test row's one-sided bound of the gain `key` (gain, over_bc), else its two-sided lower end."""
    found = row.get(f"{key}_bound")
    return row.get(f"{key}_lower") if found is None else found


def _clears(row: dict, base: float) -> bool:
    """Whether a test row beats the behaviour: its paired gain's one-sided lower bound above 0, or
    (no paired resamples) its own two-sided lower bound above the behaviour's observed value."""
    if _bound(row, "gain") is not None:
        return _bound(row, "gain") > 0
    return row["lower"] > base


def _beats_bc(rl: dict, bc: dict | None) -> bool:
    if bc is None or not bc.get("usable"):
        return True
    if _bound(rl, "over_bc") is not None:
        return _bound(rl, "over_bc") > 0
    return rl["lower"] > bc["value"]


def _evidence(row: dict, base: float, pct: str) -> str:
    if row.get("gain_lower") is not None:
        bound = ("" if row.get("gain_bound") is None else
                 f", one-sided {pct} lower bound {row['gain_bound']:+.4g}")
        return (f"its estimated gain over the behaviour's observed {base:.4g} is {row['gain']:+.4g}, "
                f"{pct} interval [{row['gain_lower']:+.4g}, {row['gain_upper']:+.4g}]{bound} over the same "
                "resampled episodes")
    return f"the {pct} lower bound of its estimate is {row['lower']:.4g}, against the behaviour's observed {base:.4g}"


def decision_of(rl: dict | None, bc: dict | None, behavior: dict, confidence: float) -> tuple[str, str]:
    """The decision and its one-sentence reason, from the finalists' test-part rows: a candidate
    beats the behaviour when its paired gain's one-sided lower bound at `confidence` is above 0
    (_clears), and the offline-RL finalist beats BC when the same bound of its paired gain over
    BC's estimate is (_beats_bc)."""
    pct = f"{100 * confidence:g}%"
    base = behavior["value"]
    bc_value = None if bc is None else bc["value"]
    if rl is not None and rl.get("usable") and _clears(rl, base) and _beats_bc(rl, bc):
        if bc is None or not bc.get("usable"):
            versus_bc = "no BC estimate was usable"
        elif _bound(rl, "over_bc") is not None:
            what = "one-sided lower bound" if rl.get("over_bc_bound") is not None else "lower bound"
            versus_bc = f"its gain over BC's estimate {bc_value:.4g} has {what} {_bound(rl, 'over_bc'):+.4g}"
        else:
            versus_bc = f"its lower bound is above BC's estimate {bc_value:.4g}"
        return "deploy", (f"Deploy {rl['policy']}: on the held-out test episodes {_evidence(rl, base, pct)}, "
                          f"and {versus_bc}.")
    if bc is not None and bc.get("usable") and _clears(bc, base):
        why = ("no offline-RL candidate's estimate was usable" if rl is None or not rl.get("usable") else
               f"the best offline-RL candidate, {rl['policy']}, does not beat both the behaviour and BC "
               f"with {pct} confidence")
        return "bc", f"Use BC ({bc['policy']}): on the held-out test episodes {_evidence(bc, base, pct)}, and {why}."
    best = max((r for r in (rl, bc) if r is not None and r.get("usable")),
               key=lambda r: _bound(r, "gain") if _bound(r, "gain") is not None else r["lower"] - base, default=None)
    detail = ("no candidate's estimate was usable" if best is None else
              f"the best, {best['policy']}: {_evidence(best, base, pct)}")
    return "behavior", (f"Keep the behaviour policy: nothing beats its observed {base:.4g} on the held-out "
                        f"test episodes with {pct} confidence ({detail}).")


# ---------------------------------------------------------------------- the whole job


def fit(data, *, budget: str | Budget = "standard", out: str | Path | None = None, resume: bool = False,
        seed: int = 0, method: str | None = None, progress: bool = True, quiet: bool = False,
        ray: str | None = None) -> Fit:
    """Take `data` (a Dataset, a dataset file or a benchmark name) to a decision; see the module's
    docstring. `out` (default: fit-<dataset>) is the folder it writes; `ray` trains the candidates
    as Ray Tune trials on that cluster ("auto", "local" or an address; tether.trials.connected),
    which must see `out` (shared storage on several machines); `method` the OPE estimator
    that decides (default: the first calibrated for the data's kind, tether.ope.calibration.default_method);
    `budget` one of BUDGETS (or a Budget of your own)."""
    from tether.data.registry import load_any
    from tether.ope.core import DEFAULT_CONFIDENCE, policies_of
    from tether.ope.evaluate import METHODS

    if not isinstance(budget, Budget) and budget not in BUDGETS:
        raise ConfigError(f"budget must be one of {', '.join(BUDGETS)}, got {budget!r}")
    if method is not None and method not in METHODS:
        raise ConfigError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be an integer of at least 0, got {seed!r}")
    from tether.domains import argument

    ray = argument("ray", ray)  # before any work
    spend = budget if isinstance(budget, Budget) else BUDGETS[budget]
    budget = budget if isinstance(budget, str) else "custom"
    ds = data if isinstance(data, Dataset) else load_any(data)
    given = None if isinstance(data, Dataset) else str(Path(data).resolve() if Path(data).is_file() else data)
    folder = Path(out) if out is not None else Path(f"fit-{Path(str(ds.origin)).stem}")
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"--out {folder} is a file, not a folder")
    if folder.exists() and any(folder.iterdir()) and not resume:
        raise ConfigError(f"{folder} already holds files; pass --resume to continue that fit, or choose "
                          "another --out")
    t0 = time.perf_counter()

    def say(text: str) -> None:
        if not quiet:
            print(f"tether fit [{time.perf_counter() - t0:6.1f} s] {text}", file=sys.stderr, flush=True)

    warnings = check_data(ds)  # before anything is printed or written: a refusal is one line
    from tether.ope.behavior import tabular_states

    tab = tabular_states(ds) if ds.discrete else None  # once: the kind, the support, on 10^5 rows seconds
    deciding, kind, uncalibrated = choose_method(ds, method, tab)
    method = deciding or "wdr"  # with no calibrated method the estimates are shown, not decided on
    if uncalibrated:
        warnings.append(f"no decision can rest on the estimates: {uncalibrated}")
    say(f"1/5 checked {ds.origin}: {ds.num_episodes:,} episodes, {ds.num_steps:,} steps, "
        f"{ds.action_space.kind} actions, {len(warnings)} warning(s)")
    digest = fingerprint(ds)
    parts = split_episodes(ds, seed)
    split = {"seed": seed, "shares": list(SPLIT), "dataset_sha256": digest,
             **{k: int(len(v)) for k, v in parts.items()}}
    split_path = folder / SPLIT_FILE
    if resume and split_path.exists():
        before = json.loads(split_path.read_text())
        if before.get("dataset_sha256") != digest or before.get("seed") != seed:
            raise ConfigError(f"{folder} was fitted on other data or another seed ({split_path}); "
                              "choose another --out")
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write(split_path, json.dumps({**split, **{k: v.tolist() for k, v in parts.items()}}).encode())
    train, select, test = (ds.select_episodes(parts[k], origin=f"{ds.origin} ({k} part)") for k in
                           ("train", "select", "test"))
    say(f"2/5 split by seed {seed}: {split['train']} episodes to train on, {split['select']} to choose "
        f"on, {split['test']} to decide on")

    say(f"3/5 training candidates ({budget} budget)")
    trained = train_candidates(train, spend, folder / "candidates", seed, resume, say, progress,
                               tabular=kind == "tabular", ray=ray)
    survivors, out_rows = [], []
    for name, algo, options, run in trained:
        fired = _fired(run)
        if fired:
            out_rows.append({"candidate": name, "algo": algo, "options": options, "diverged": fired,
                             "why": f"out: the divergence alarm fired for seed(s) {', '.join(map(str, fired))}"})
            say(f"  {name}: out (divergence alarm, seeds {fired})")
            if len(fired) < len(run.seeds):
                survivors.append((name, algo, options, run, [s for s in run.seeds if s not in fired]))
        else:
            survivors.append((name, algo, options, run, list(run.seeds)))

    tables, failed = table_candidates(train, spend, say)
    out_rows += failed
    survivors += [(t.name, t.algo, t.options, t, [0]) for t in tables]

    def policy_on(candidate, seed: int, part: Dataset):
        if isinstance(candidate, TableCandidate):
            return candidate.ope_policy()
        found, _, _, src = policies_of([candidate], part)
        return found[[q for _, q in src].index(seed)]

    say(f"4/5 estimating {sum(len(s[4]) for s in survivors)} policies on the selection part ({method})")
    policies, names, kinds, sources = [], [], [], []
    for name, algo, options, run, seeds in survivors:
        for s in seeds:
            policies.append(policy_on(run, s, select))
            names.append(f"{name}/seed{s}")
            kinds.append("bc" if algo == "bc" else "rl")
            sources.append((name, algo, options, run, s))
    if not policies:
        raise ConfigError("every candidate diverged; nothing is left to evaluate")
    support = whole_log_support(ds, tab)
    chooser = selection_confidence(len(policies), DEFAULT_CONFIDENCE)
    _, rows = estimate(policies, names, kinds, select, method, spend, seed, support, chooser, fallback=train,
                       choosing=True)
    for row, role, (name, algo, options, _, s) in zip(rows, kinds, sources, strict=True):
        row.update(candidate=name, algo=algo, options=options, seed=s, kind=role, confidence=chooser)
    if method == "model":  # the count model decides: a SPIBB table by what the selection part alone shows
        tables = [i for i, src in enumerate(sources) if isinstance(src[3], TableCandidate)]
        for i, value in zip(tables, pessimistic_values([policies[i] for i in tables], select, seed), strict=True):
            rows[i]["pessimistic"] = value

    finalists = [i for i in (finalist(rows, "rl"), finalist(rows, "bc")) if i is not None]
    say(f"5/5 deciding on the test part: {', '.join(names[i] for i in finalists) or 'no usable candidate'}")
    test_rows = {}
    behavior_ev = None
    replanned = {}
    if finalists:  # a SPIBB finalist is planned again on the training and selection parts together
        if any(isinstance(sources[i][3], TableCandidate) for i in finalists):
            both = ds.select_episodes(np.sort(np.concatenate([parts["train"], parts["select"]])),
                                      origin=f"{ds.origin} (train and select parts)")
            for i in finalists:
                if isinstance(sources[i][3], TableCandidate):
                    grid = [(sources[i][1], sources[i][2])]
                    again, _ = table_candidates(both, dataclasses.replace(spend, grid={"tabular": grid}), say)
                    if again:
                        replanned[i] = again[0]
        for i, table in replanned.items():  # what is decided on, reported and exported from here on
            survivors = [(n, a, o, table if n == sources[i][0] else r, ss) for n, a, o, r, ss in survivors]
        final_policies = [policy_on(replanned.get(i, sources[i][3]), sources[i][4], test) for i in finalists]
        ev, trows = estimate(final_policies, [names[i] for i in finalists], [kinds[i] for i in finalists],
                             test, method, spend, seed, support,
                             fallback=both if replanned else train)
        behavior_ev = ev.behavior
        for i, tr in zip(finalists, trows, strict=True):
            test_rows[kinds[i]] = {**tr, "candidate": rows[i]["candidate"], "algo": rows[i]["algo"],
                                   "options": rows[i]["options"], "seed": rows[i]["seed"]}
            if i in replanned:
                test_rows[kinds[i]]["planned_on"] = "train and select parts"
        if len(finalists) == 2 and test_rows["rl"].get("usable") and test_rows["bc"].get("usable"):
            from tether.ope.core import paired_bound, paired_gain

            rl_e, bc_e = (p.estimates[method] for p in ev.policies)
            over = paired_gain(rl_e, bc_e, DEFAULT_CONFIDENCE)
            if over is not None:
                test_rows["rl"].update(over_bc=over[0], over_bc_lower=over[1], over_bc_upper=over[2],
                                       over_bc_bound=paired_bound(rl_e, bc_e, DEFAULT_CONFIDENCE))
    else:
        from tether.ope.core import behavior_value, dataset_gamma

        behavior_ev = behavior_value(test, dataset_gamma(test, None), bootstrap=spend.bootstrap, seed=seed)
    behavior = {"value": behavior_ev.value, "lower": behavior_ev.lower, "upper": behavior_ev.upper,
                "episodes": split["test"]}
    truth = simulator_truth(ds)
    if truth is not None:  # simulator data: the true value beside every estimate, marked as such
        for r, (_, _, _, run, s) in zip(rows, sources, strict=True):  # rows are the sources' estimates
            r["true_value"] = truth(run)[run.seed_index(s)]
        for i in finalists:  # what the test part decided on: a SPIBB finalist as planned again
            run, s = replanned.get(i, sources[i][3]), sources[i][4]
            test_rows[kinds[i]]["true_value"] = truth(run)[run.seed_index(s)]
        behavior["true_value"] = truth(None)

    decision, reason = decision_of(test_rows.get("rl"), test_rows.get("bc"), behavior, DEFAULT_CONFIDENCE)
    if uncalibrated:
        decision, reason = "behavior", (f"Keep the behaviour policy: no estimator's interval has been shown "
                                        f"to hold its level on {calibration_words(kind)}, so no estimate "
                                        "here is evidence enough to replace it.")
    chosen = {"deploy": test_rows.get("rl"), "bc": test_rows.get("bc"), "behavior": None}[decision]
    policy = None
    if chosen is not None:
        run = next(r for n, _, _, r, _ in survivors if n == chosen["candidate"])
        if isinstance(run, TableCandidate):
            policy = run
            part = "training and selection parts'" if chosen.get("planned_on") else "training part's"
            chosen = {**chosen, "run": None, "planned": f"from the {part} counts (no run folder)"}
        else:
            policy = run.policy(chosen["seed"])
            chosen = {**chosen, "run": str(Path("candidates") / chosen["candidate"])}

    result = Fit(decision, reason, policy, chosen, behavior, test_rows.get("bc"), rows + out_rows,
                 folder, split=split, warnings=warnings, method=method, data_kind=kind, data=given)
    if policy is not None:
        result.exported = _export(policy, folder, say)
    result.report = _write_report(result, ds, budget, method, truth is not None)
    atomic_write(folder / DECISION_FILE, json.dumps(_jsonable(result.to_dict()), indent=1).encode())
    say(f"done: {decision}")
    return result


def simulator_truth(ds: Dataset):
    """For simulator data whose true values tether can compute exactly, a function run -> each
    seed's true value (run None: the behaviour's); None for everything else."""
    if ds.metadata.get("simulator") != "icu-sepsis":
        return None
    from tether.envs import sepsis

    cache = {}

    def value(run):
        if run is None:  # the behaviour that logged the data: its exact value is in the metadata
            return float(ds.metadata["true_values"]["behavior"])
        key = id(run)
        if key not in cache:  # the policy fit evaluates and deploys: a run's greedy act, a table's probs
            cache[key] = ([sepsis.true_value(run.action_probs(sepsis.observations()))]
                          if isinstance(run, TableCandidate) else sepsis.true_value_of_run(run, greedy=True))
        return cache[key]

    return value


def _export(policy, folder: Path, say) -> list[Path]:
    from tether.extras import installed

    if isinstance(policy, TableCandidate):
        policy.export(folder / "policy.npz")
        say("a tabular policy exports as policy.npz only (a lookup table; tether's NumPy loader reads it)")
        return [folder / "policy.npz"]
    written = []
    formats = ["npz"] + (["onnx"] if installed("onnx") else [])
    for ext in formats:
        path = folder / f"policy.{ext}"
        policy.export(path)
        written.append(path)
    if "onnx" not in formats:
        say("the onnx extra is not installed: exported policy.npz only (pip install 'tether[onnx]')")
    return written


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if dataclasses.is_dataclass(x):
        return _jsonable(dataclasses.asdict(x))
    return x


def _fmt(x) -> str:
    return "—" if x is None else f"{x:.4g}"


def _gain(row: dict, key: str) -> str:
    return f"{row[key]:+.4g} [{row[key + '_lower']:+.4g}, {row[key + '_upper']:+.4g}]"


def _write_report(result: Fit, ds: Dataset, budget: str, method: str, simulator: bool) -> Path:
    from tether.report.document import Document

    doc = Document(f"tether fit: {ds.origin}")
    kind = {"deploy": "yes", "bc": "unclear", "behavior": "no"}[result.decision]
    doc.verdict(result.reason, kind)
    b = result.behavior
    lines = [f"Behaviour's observed value on the test part: {_fmt(b['value'])} "
             f"[{_fmt(b['lower'])}, {_fmt(b['upper'])}] over {b['episodes']} episodes."]
    if result.chosen is not None:
        c = result.chosen
        lines.append(f"Chosen: {c['policy']} ({method}): {_fmt(c['value'])} [{_fmt(c['lower'])}, {_fmt(c['upper'])}]"
                     + (f"; gain over the behaviour {_gain(c, 'gain')}" if c.get("gain") is not None else "")
                     + (f"; over BC {_gain(c, 'over_bc')}" if c.get("over_bc") is not None else "")
                     + (f"; true value {_fmt(c.get('true_value'))} (simulator)" if simulator else "") + ".")
    if simulator:
        lines.append(f"Simulator data: the true values below are exact ({ds.metadata.get('simulator')}'s "
                     f"model), shown so the estimates can be checked; the behaviour's is {_fmt(b.get('true_value'))}.")
    doc.bullets(lines)
    s = result.split
    doc.para(f"Episodes split by seed {s['seed']}: {s['train']} to train on, {s['select']} to choose the "
             f"finalists on, {s['test']} to decide on (no candidate was trained or chosen on them). "
             f"Budget {budget}; estimator {method} with a bootstrap interval. A candidate's gain is its "
             "estimate minus the behaviour's observed value on the same resampled episodes, so the two "
             "estimates' common noise cancels; the decision asks that gain's one-sided 95% lower bound "
             "to lie above 0.")
    if result.warnings:
        doc.heading("What weakens the evidence")
        doc.bullets(result.warnings)
    levels = {r["confidence"] for r in result.candidates if "confidence" in r}
    ranked = any("pessimistic" in r for r in result.candidates)
    doc.heading("Candidates on the selection part")
    if levels:
        doc.para(f"Intervals at {100 * max(levels):.4g}%: the 95% level corrected (Bonferroni) for the number "
                 "of candidates" + ("." if ranked else ", which the finalists are chosen by; the correction "
                                    "favours a candidate whose estimate is precise."))
    if ranked:
        doc.para("The offline-RL finalist is, of the SPIBB tables whose estimated gain over the behaviour is "
                 "positive, the one with the largest pessimistic value: the count model of the selection part "
                 "alone, every state-action pair it never shows ending the episode at the lowest return the "
                 "rewards allow. The estimates beside it take such pairs from the training part's counts, which "
                 "is what planned the tables. Where no table gains, and for BC, the finalist has the largest "
                 "lower end of its gain's 95% interval.")
    header = (["policy", method, "interval", "gain over the behaviour", "fqe"] + (["pessimistic"] if ranked else [])
              + ["usable"] + (["true value (simulator)"] if simulator else []))
    table = []
    for r in result.candidates:
        if "policy" not in r:
            table.append([r["candidate"], "—", "—", "—", "—"] + (["—"] if ranked else []) + [r["why"]]
                         + (["—"] if simulator else []))
            continue
        table.append([r["policy"], _fmt(r["value"]), f"[{_fmt(r['lower'])}, {_fmt(r['upper'])}]",
                      _gain(r, "gain") if r.get("gain") is not None else "—", _fmt(r.get("fqe"))]
                     + ([_fmt(r.get("pessimistic"))] if ranked else [])
                     + ["yes" if r.get("usable") else r.get("why", "no")]
                     + ([_fmt(r.get("true_value"))] if simulator else []))
    doc.table(header, table)
    doc.heading("Training curves and divergence monitors")
    try:
        from tether.report.runs import _training_figure, _values_figure, read_run_folder

        found = [read_run_folder(p) for p in sorted((result.out / "candidates").iterdir()) if p.is_dir()]
        doc.figure("training.png", _training_figure(found), "losses per candidate and seed")
        valued = [r for r in found if any("q_data" in m for m in r.metrics)]
        if valued:
            doc.figure("values.png", _values_figure(valued, None), "Q at the data (solid) and off it (dashed)")
    except Exception as e:  # a figure is evidence, not the decision: say why it is missing
        doc.para(f"(figures not drawn: {type(e).__name__}: {e})", "note")
    path = result.out / REPORT_FILE
    doc.write(path)
    return path
