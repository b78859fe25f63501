"""Every estimator for every policy on one dataset: what `tether ope` prints and writes."""

from __future__ import annotations

from dataclasses import dataclass, field

from tether.data.dataset import Dataset
from tether.domains import arguments
from tether.ope import calibration, dr, fqe, fqe_continuous, importance, model, shift
from tether.ope.behavior import Behavior, behavior_of, tabular_states
from tether.ope.core import (
    DEFAULT_BOOTSTRAP,
    DEFAULT_CONFIDENCE,
    Estimate,
    OPEError,
    Policy,
    behavior_value,
    check_policy,
    dataset_gamma,
    is_run,
    policies_of,
    value_range,
)
from tether.ope.inputs import prepare

METHODS = ("is", "pdis", "wis", "cwpdis", "fqe", "dr", "wdr", "model")
DESCRIPTIONS = {**importance.NAMES, **dr.NAMES, "fqe": "fitted Q evaluation",
                "model": "count-based tabular model, exact linear solve"}
NEEDS_FQE = ("fqe", "dr", "wdr")


def parse_methods(text: str | list[str] | tuple[str, ...]) -> list[str]:
    """"all" or a comma list of METHODS; an empty list, or an empty name in one, is refused."""
    raw = text.split(",") if isinstance(text, str) else list(text)
    items = [str(m).strip().lower() for m in raw]
    if not items or "" in items:
        given = text if isinstance(text, str) else ",".join(map(str, raw))
        raise OPEError(f"the method list {given!r} {'is empty' if not given.strip() else 'has an empty name'}; "
                       f"give all, or a comma list of {', '.join(METHODS)}")
    if items == ["all"]:
        return list(METHODS)
    unknown = [m for m in items if m not in METHODS]
    if unknown:
        raise OPEError(f"unknown OPE method {', '.join(unknown)}; known: all, {', '.join(METHODS)}")
    return items


NEEDS_Q = ("fqe", "dr", "wdr", "model")  # the estimates that rest on values off the data


@dataclass
class PolicyResult:
    name: str
    estimates: dict[str, Estimate]
    overlap: dict
    state_shift: dict = field(default_factory=lambda: {"checked": False})

    def to_dict(self) -> dict:
        return {"policy": self.name, "overlap": self.overlap, "state_shift": self.state_shift,
                "estimates": {m: e.to_dict() for m, e in self.estimates.items()}}


@dataclass
class Evaluation:
    dataset: str
    gamma: float
    behavior: Estimate  # the behaviour's own discounted return, on-policy
    behavior_model: str  # where π_b came from, in words
    policies: list[PolicyResult]
    settings: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    value_range: tuple[float, float] | None = None  # the values the logged rewards allow
    notes: list[str] = field(default_factory=list)  # what was evaluated, where it is not obvious
    data_kind: str = "features"  # tether.ope.calibration.KINDS: which coverage the gate relies on

    def to_dict(self) -> dict:
        return {"dataset": self.dataset, "gamma": self.gamma, "value_range": self.value_range,
                "notes": self.notes, "data_kind": self.data_kind,
                "behavior": self.behavior.to_dict(),
                "behavior_model": self.behavior_model, "settings": self.settings,
                "warnings": self.warnings, "policies": [p.to_dict() for p in self.policies]}


def evaluate(policies: list, dataset: Dataset, methods="all", *, names: list[str] | None = None,
             gamma: float | None = None, behavior: str | Behavior = "auto",
             bootstrap: int = DEFAULT_BOOTSTRAP, confidence: float = DEFAULT_CONFIDENCE, seed: int = 0,
             fqe_steps: int = 20_000, fqe_bootstrap: int | None = None, fqe_config: dict | None = None,
             state_shift: bool | shift.ShiftCheck = False, model_fallback: Dataset | None = None,
             model_unseen: str = "refuse") -> Evaluation:
    """Each method's Estimate for each policy (an OPE Policy, or a run — tether.engine.Run or a
    run folder — for every seed of it); the behaviour model and FQE are fitted once.
    state_shift=True also runs tether.ope.shift's check for each policy (a dynamics model fitted
    once, or the one given: a ShiftCheck from shift.prepare_check on this dataset): a flagged
    policy's fqe, dr, wdr and model estimates carry its warning. model_fallback: a dataset whose
    counts the model estimator uses for the state-action pairs this one never shows
    (tether.ope.model; fit passes its training part), and model_unseen what it does with a pair
    neither shows (model.estimate_many's `unseen`)."""
    bootstrap, confidence, seed, fqe_steps, fqe_bootstrap = arguments(
        bootstrap=bootstrap, confidence=confidence, seed=seed, fqe_steps=fqe_steps,
        fqe_bootstrap=fqe_bootstrap).values()  # gamma: dataset_gamma
    methods = parse_methods(methods)
    if fqe_bootstrap is None:  # FQE's own interval needs its refits; DR and WDR use the full fit only
        fqe_bootstrap = fqe.FQE_BOOTSTRAP if "fqe" in methods else 0
    if any(is_run(p) for p in policies):  # runs and run folders: every seed's policy
        policies, found, _, _ = policies_of(policies, dataset)
        names = names or found
    for p in policies:
        check_policy(p, dataset)
    g = dataset_gamma(dataset, gamma)
    names = names or [getattr(p, "name", f"policy {i}") for i, p in enumerate(policies)]
    discrete = dataset.discrete
    tab = tabular_states(dataset) if discrete else None
    b = behavior
    if not isinstance(b, Behavior):
        b = behavior_of(dataset, b, seed=seed, tab=tab, support=True)
    fitted = None
    if any(m in NEEDS_FQE for m in methods):
        fitter = fqe.fit if discrete else fqe_continuous.fit
        fitted = fitter(policies, dataset, gamma=g, steps=fqe_steps, bootstrap=fqe_bootstrap, seed=seed,
                        config=fqe_config)
    check = state_shift if isinstance(state_shift, shift.ShiftCheck) else (
        shift.prepare_check(dataset, g, seed=seed) if state_shift else None)
    control = check.control() if check is not None else None
    allowed = value_range(dataset, g)
    counted = None  # the count model's estimates: every resample's model counted once for all policies
    if "model" in methods and discrete and tab is not None:
        counted = model.estimate_many(policies, dataset, gamma=g, bootstrap=bootstrap, confidence=confidence,
                                      seed=seed, fallback=model_fallback, unseen=model_unseen)
    results = []
    for i, p in enumerate(policies):
        inp = prepare(p, dataset, gamma=g, behavior=b, seed=seed)
        diverged = None
        if fitted is not None:
            diverged = (fqe.divergence(fitted, i, dataset, inp.pi) if discrete
                        else fitted.divergence(i, dataset))
        out: dict[str, Estimate] = {}
        for m in methods:
            if m in importance.VALUES:
                out[m] = importance.from_inputs(m, inp, bootstrap=bootstrap, confidence=confidence, seed=seed)
            elif m == "fqe":
                est = fqe.estimate_from_fit(fitted, i, confidence, allowed)
                if not discrete:
                    est.details["policy"] = ("the deterministic policy itself" if p.smoothing is not None
                                             else "the stochastic policy, sampled actions backed up")
                problem = inp.support_problem() or diverged
                if problem:
                    est = Estimate("fqe", None, None, None,
                                   {**est.details, "unsupported_value": est.value}, unsupported=problem)
                out[m] = est
            elif m in dr.VALUES and diverged:
                out[m] = Estimate(m, None, None, None, {"model": "fqe"}, unsupported=diverged)
            elif m in dr.VALUES:
                out[m] = dr.from_inputs(m, inp, fitted.q[i][0] if discrete else fitted.dr_model(i), bootstrap=bootstrap, confidence=confidence,
                                        seed=seed, model_details={"steps": fitted.steps,
                                                                  "value": float(fitted.values(i)[0])})
            elif m == "model":
                if not discrete:
                    out[m] = Estimate.refused("model", "the count-based model needs discrete actions; "
                                              f"{dataset.origin} has continuous ones")
                elif tab is None:
                    out[m] = Estimate.refused("model", "not tabular data: the observations take too many "
                                              "distinct values for a count-based model")
                else:
                    out[m] = counted[i]
        moved = {"checked": False} if check is None else check.report(p, control)
        words = shift.warning(moved)
        for m in NEEDS_Q:
            if words and m in out and out[m].supported:
                out[m].warnings.append(words)
        results.append(PolicyResult(names[i], out, inp.overlap, moved))
    return Evaluation(
        dataset=dataset.origin, gamma=g,
        behavior=behavior_value(dataset, g, bootstrap=bootstrap, confidence=confidence, seed=seed),
        behavior_model=b.describe(), policies=results,
        settings={"methods": methods, "bootstrap": bootstrap, "confidence": confidence, "seed": seed,
                  "fqe_steps": fqe_steps, "fqe_bootstrap": fqe_bootstrap, "state_shift": check is not None,
                  "fqe_config": None if fitted is None else {"hidden": list(fitted.config.hidden),
                                                             "learning_rate": fitted.config.learning_rate,
                                                             "target_update_period": fitted.config.target_update_period}},
        warnings=list(b.warnings),
        value_range=allowed,
        notes=[] if discrete else [p.describe() for p in policies if hasattr(p, "describe")],
        data_kind=calibration.data_kind(discrete, tab is not None),
    )


def estimate(policy: Policy, dataset: Dataset, method: str = "wdr", **kwargs) -> Estimate:
    """One method's estimate of one policy (see evaluate for the options)."""
    (m,) = parse_methods([method])
    if m == "model" and not dataset.discrete:
        raise OPEError(f"the count-based model needs discrete actions; {dataset.origin} has continuous ones")
    if m == "model":  # asked for by name, non-tabular data is an error rather than a table entry
        keep = {k: v for k, v in kwargs.items() if k in ("gamma", "bootstrap", "confidence", "seed")}
        return model.estimate(policy, dataset, **keep)
    return evaluate([policy], dataset, [m], **kwargs).policies[0].estimates[m]


def _fmt(x: float | None) -> str:
    return "—" if x is None else f"{x:.4g}"


def rows(ev: Evaluation) -> list[list[str]]:
    """Table rows: policy, method, value, interval, ESS, note."""
    out = []
    for p in ev.policies:
        for m, e in p.estimates.items():
            if e.supported:
                interval = "—" if e.lower is None else f"[{_fmt(e.lower)}, {_fmt(e.upper)}]"
                ess = e.details.get("ess")
                note = "; ".join(e.warnings)
                out.append([p.name, m, _fmt(e.value), interval, "—" if ess is None else f"{ess:.1f}", note])
            else:
                out.append([p.name, m, "unsupported", "—", "—", e.unsupported])
    return out


def shift_lines(ev: Evaluation) -> list[str]:
    """One line per policy whose state shift was checked."""
    out = []
    for p in ev.policies:
        r = p.state_shift
        if r.get("checked"):
            out.append(f"state shift of {p.name}: {100 * r['off_data']:.1f}% of the states predicted over "
                       f"{r['horizon']} steps from {r['starts']} logged starts are off the data (the "
                       f"behaviour's nearest-neighbour clone: {100 * r['off_data_control']:.1f}%)"
                       + (": FLAGGED" if r["flagged"] else ""))
    return out


def observed(ev: Evaluation) -> str:
    b = ev.behavior
    return (f"behaviour's observed discounted return (γ = {ev.gamma:g}): {b.value:.4g} "
            f"[{_fmt(b.lower)}, {_fmt(b.upper)}] over {b.details['episodes']} episodes")
