"""What every off-policy estimator shares: the policy it evaluates, the Estimate it returns, the
episodes as padded [episode, step] arrays, and the checks that refuse what cannot be estimated."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tether.data.dataset import Dataset, metadata_gamma
from tether.data.spaces import ActionSpace, Discrete
from tether.domains import argument
from tether.errors import TetherError

DEFAULT_CONFIDENCE = 0.95
DEFAULT_BOOTSTRAP = 200  # resamples of the episodes behind every percentile interval


class OPEError(TetherError):
    """An evaluation that cannot be run as asked: mismatched spaces, no overlap, bad probabilities."""


class Policy(Protocol):
    """What an estimator needs from the evaluated policy: its action distribution per observation.

    action_space: the space the policy acts in; action_probs(obs [N, d]) -> [N, n] rows summing to 1.
    Continuous actions: a policy with `gaussian(obs) -> (mean, std)` in action units, or
    `unit_gaussian(obs) -> (loc, scale)` in unit actions and a `squash` ("clip" or "tanh"), and
    `smoothing` (tether.ope.continuous: GaussianPolicy, DeterministicPolicy; ContinuousRunPolicy,
    StochasticRunPolicy).
    """

    action_space: ActionSpace

    def action_probs(self, observations: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class TabularPolicy:
    """pi[s, a] over states that the observations encode one-hot (the two-state MDP) or by
    `state_of(obs) -> int array`."""

    pi: np.ndarray
    name: str = "tabular"
    state_of: object = None

    @property
    def action_space(self) -> Discrete:
        return Discrete(int(self.pi.shape[1]))

    def action_probs(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations)
        states = self.state_of(obs) if self.state_of is not None else np.argmax(obs, axis=1)
        return np.asarray(self.pi, dtype=np.float64)[states]


@dataclass(frozen=True)
class FunctionPolicy:
    """A policy given as a function obs [N, d] -> probabilities [N, n] (e.g. a scripted expert)."""

    fn: object
    n_actions: int
    name: str = "policy"

    @property
    def action_space(self) -> Discrete:
        return Discrete(self.n_actions)

    def action_probs(self, observations: np.ndarray) -> np.ndarray:
        return np.asarray(self.fn(np.asarray(observations, np.float32)), dtype=np.float64)


@dataclass
class RunPolicy:
    """One seed of a trained run, as tether deploys it: greedy `act` (one-hot probabilities), or
    with stochastic=True the algorithm's own action_probs (e.g. BC's softmax)."""

    run: object  # tether.engine.Run
    index: int
    stochastic: bool = False

    @property
    def action_space(self) -> ActionSpace:
        return self.run.spec.action_space

    @property
    def name(self) -> str:
        where = self.run.path.name if self.run.path is not None else self.run.algo.name
        return f"{where}/seed{self.run.seeds[self.index]}"

    def action_probs(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations, np.float32)
        out = []
        for start in range(0, len(obs), 65_536):  # bounded device memory on 100k-step sets
            chunk = obs[start:start + 65_536]
            if self.stochastic:
                out.append(self.run.action_probs(chunk)[self.index])
            else:
                acts = self.run.act(chunk)[self.index].astype(np.int64)
                out.append(np.eye(self.run.spec.num_actions)[acts])
        return np.concatenate(out).astype(np.float64)


@dataclass
class ContinuousRunPolicy:
    """One seed of a trained continuous run: its deterministic `act`, as tether deploys it. FQE
    evaluates act itself; the density-based estimators its Gaussian smoothing of σ = `smoothing`
    in unit actions (tether.ope.continuous.DeterministicPolicy explains the rule)."""

    run: object  # tether.engine.Run
    index: int
    smoothing: float

    @property
    def action_space(self) -> ActionSpace:
        return self.run.spec.action_space

    name = RunPolicy.name

    def actions(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations, np.float32)
        out = [np.asarray(self.run.act(obs[i:i + 65_536])[self.index], np.float64)
               for i in range(0, len(obs), 65_536)]
        return np.concatenate(out).reshape(len(obs), self.action_space.dim)

    def gaussian(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from tether.ope.continuous import half_range

        mean = self.actions(observations)
        return mean, np.broadcast_to(self.smoothing * half_range(self.action_space), mean.shape).copy()

    def describe(self) -> str:
        from tether.ope.continuous import smoothing_words

        return smoothing_words(self.name, self.smoothing, self.action_space)


@dataclass
class StochasticRunPolicy:
    """One seed of a trained continuous run as its actor's own stochastic policy (`--stochastic`):
    the algorithm's action_dist N(loc(s), scale(s)²) in unit actions, clipped or tanh-squashed into
    the bounds as `run.algo.squash` says. Every estimator evaluates it: IS weighs by its density,
    FQE backs up sampled actions."""

    run: object  # tether.engine.Run
    index: int

    smoothing = None  # the policy is itself stochastic: nothing is added for the IS family
    action_space = ContinuousRunPolicy.action_space
    name = RunPolicy.name

    @property
    def squash(self) -> str:
        return self.run.algo.squash

    def unit_gaussian(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(observations, np.float32)
        locs, scales = [], []
        for i in range(0, len(obs), 65_536):
            loc, scale = self.run.action_dist(obs[i:i + 65_536])
            locs.append(loc[self.index])
            scales.append(scale[self.index])
        return np.concatenate(locs).astype(np.float64), np.concatenate(scales).astype(np.float64)

    def describe(self) -> str:
        from tether.ope.continuous import squash_words

        return (f"{self.name}: the actor's own stochastic policy ({self.run.algo.name}: "
                f"{squash_words(self.squash)}); every estimator evaluates it, FQE by sampled actions")


def run_policies(run, stochastic: bool = False, dataset: Dataset | None = None,
                 smoothing: float | None = None) -> list[RunPolicy] | list[ContinuousRunPolicy] | list[StochasticRunPolicy]:
    """Every seed's policy of a run; with a dataset, refuse a run trained on other spaces.
    Continuous runs: `smoothing` σ (unit actions; default DEFAULT_SMOOTHING) for the IS family, or
    with stochastic=True the actor's own distribution (StochasticRunPolicy) where it has one."""
    if dataset is not None:
        where = run.path if run.path is not None else run.algo.name
        if run.spec.obs_dim != dataset.obs_dim:
            raise OPEError(f"run {where} takes observations of {run.spec.obs_dim} values but "
                           f"{dataset.origin} has {dataset.obs_dim}")
        if run.spec.action_space != dataset.action_space:
            raise OPEError(f"run {where} acts in {run.spec.action_space.to_dict()} but {dataset.origin} "
                           f"logs actions in {dataset.action_space.to_dict()}")
    if run.spec.action_space.kind == "continuous":
        from tether.ope.continuous import DEFAULT_SMOOTHING

        where = run.path if run.path is not None else run.algo.name
        if stochastic:
            deterministic = (f"run {where} ({run.algo.name}) has a deterministic actor, with no density "
                             "at the logged actions: drop --stochastic (the IS family then evaluates the "
                             "Gaussian smoothing of act, --smoothing)")
            if not run.algo.stochastic:
                raise OPEError(deterministic)
            _, scale = run.action_dist(np.zeros((1, run.spec.obs_dim), np.float32))
            if not np.all(scale > 0):  # an algorithm whose config chose a deterministic actor (bc)
                raise OPEError(deterministic)
            return [StochasticRunPolicy(run, i) for i in range(len(run.seeds))]
        sigma = DEFAULT_SMOOTHING if smoothing is None else float(smoothing)
        if not 0.0 <= sigma <= 10.0:
            raise OPEError(f"smoothing must be between 0 and 10 (unit actions), got {sigma:g}")
        return [ContinuousRunPolicy(run, i, sigma) for i in range(len(run.seeds))]
    if dataset is not None and stochastic and not run.algo.stochastic:
        where = run.path if run.path is not None else run.algo.name
        raise OPEError(f"run {where} ({run.algo.name}) has no action probabilities; drop --stochastic")
    return [RunPolicy(run, i, stochastic) for i in range(len(run.seeds))]


@dataclass
class Estimate:
    """An estimator's answer: value and interval, or an explicit refusal.

    value/lower/upper are None exactly when `unsupported` says why the data cannot tell; never NaN.
    details: the method's own numbers (effective sample size, bootstrap count, the bound used, ...).
    """

    method: str
    value: float | None
    lower: float | None
    upper: float | None
    details: dict = field(default_factory=dict)
    unsupported: str | None = None
    warnings: list[str] = field(default_factory=list)
    # each bootstrap resample's value, in the order of resample_counts(episodes, bootstrap, seed):
    # estimates of one part with one seed share their resamples, so differences pair (paired_gain)
    samples: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def supported(self) -> bool:
        return self.unsupported is None

    def to_dict(self) -> dict:
        return {"method": self.method, "value": self.value, "lower": self.lower, "upper": self.upper,
                "supported": self.supported, "unsupported": self.unsupported,
                "warnings": list(self.warnings), "details": _jsonable(self.details)}

    @classmethod
    def refused(cls, method: str, reason: str, **details) -> Estimate:
        return cls(method, None, None, None, dict(details), unsupported=reason)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else str(float(x))
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


# ---------------------------------------------------------------------- sanity before evidence

MIN_ESS = 30  # effective episodes below which a weighted estimate's interval is not evidence
MAX_UNDEFINED = 0.10  # share of undefined bootstrap resamples beyond which an interval is not evidence
RANGE_SLACK = 0.01  # of the value range: an estimate further outside it is biased


def value_range(dataset: Dataset, gamma: float) -> tuple[float, float]:
    """The values the logged rewards allow (tether.data.audit.value_range; with γ = 1 the longest
    episode bounds the horizon)."""
    from tether.data.audit import value_range as reward_range

    return reward_range(float(dataset.rewards.min()), float(dataset.rewards.max()), gamma,
                        horizon=int(dataset.episode_lengths.max()))


def vet(est: Estimate, allowed: tuple[float, float] | None) -> Estimate:
    """The checks every estimate passes before it counts as evidence; the first that fails makes
    it unsupported, its numbers kept in details (unsupported_value, unsupported_interval):

    - the estimate lies within the values the rewards allow (`allowed`, with RANGE_SLACK);
    - a doubly robust interval has a width where its weights are thin (ESS at the horizon below
      MIN_ESS): else it is its model's value with no uncertainty (a model's or FQE's interval
      may have none where the data determines the value, e.g. deterministic returns);
    - at most MAX_UNDEFINED of its bootstrap resamples were undefined;
    - the importance weights it rests on (details["ess_basis"]) are worth at least MIN_ESS episodes.
    """
    if not est.supported or est.value is None:
        return est
    d = est.details
    problem = None
    span = None if allowed is None else allowed[1] - allowed[0]
    if allowed is not None and not (allowed[0] - RANGE_SLACK * span <= est.value <= allowed[1] + RANGE_SLACK * span):
        problem = (f"the estimate {est.value:.4g} lies outside the values {allowed[0]:.4g} to "
                   f"{allowed[1]:.4g} the rewards allow, so its model or weights are biased here")
    elif (est.method in ("dr", "wdr") and est.lower is not None and span and est.upper - est.lower <= 1e-9 * span
          and d.get("ess_horizon") is not None and d["ess_horizon"] < MIN_ESS):
        problem = (f"its interval [{est.lower:.4g}, {est.upper:.4g}] has no width while its weights are worth "
                   f"{d['ess_horizon']:.3g} episodes: it is the model's value with the model's own "
                   "uncertainty left out, not evidence")
    elif d.get("bootstrap") and d.get("undefined_resamples", 0) > MAX_UNDEFINED * d["bootstrap"]:
        problem = (f"{d['undefined_resamples']} of its {d['bootstrap']} bootstrap resamples were undefined "
                   f"(more than {100 * MAX_UNDEFINED:g}%): the interval rests on the rest")
    elif d.get("ess_basis") is not None and d["ess_basis"] < MIN_ESS:
        problem = (f"its importance weights are worth {d['ess_basis']:.3g} of the {d.get('episodes', '?')} "
                   f"episodes, fewer than {MIN_ESS}: the interval cannot be trusted")
    if problem is None:
        return est
    details = {**d, "unsupported_value": est.value, "unsupported_interval": [est.lower, est.upper]}
    return Estimate(est.method, None, None, None, details, unsupported=problem, warnings=est.warnings)


def dataset_gamma(dataset: Dataset, gamma: float | None) -> float:
    """`gamma` as given (tether.domains' argument), else the dataset's metadata gamma."""
    if gamma is not None:
        return argument("gamma", gamma)
    g = metadata_gamma(dataset.metadata, dataset.origin)
    if g is None:
        raise OPEError(f"{dataset.origin} has no gamma in its metadata; pass gamma (--gamma)")
    return g


def check_policy(policy: Policy, dataset: Dataset) -> None:
    """Refuse a policy whose action space differs from the dataset's, or of the wrong kind."""
    space = getattr(policy, "action_space", None)
    if not dataset.discrete and not (hasattr(policy, "gaussian") or hasattr(policy, "unit_gaussian")):
        raise OPEError(f"{dataset.origin} has continuous actions but the policy gives no action "
                       "distribution for them (use tether.ope.GaussianPolicy or DeterministicPolicy)")
    if space != dataset.action_space:
        have = space.to_dict() if hasattr(space, "to_dict") else space
        raise OPEError(f"the policy's action space {have} differs from the dataset's "
                       f"{dataset.action_space.to_dict()} in {dataset.origin}")


def policy_probs(policy: Policy, observations: np.ndarray, where: str) -> np.ndarray:
    """The policy's probabilities at observations, checked: finite, non-negative, rows sum to 1."""
    p = np.asarray(policy.action_probs(observations), dtype=np.float64)
    n = int(policy.action_space.n)
    if p.shape != (len(observations), n):
        raise OPEError(f"the policy returned probabilities of shape {p.shape} for {len(observations)} "
                       f"observations of {where}; expected ({len(observations)}, {n})")
    bad = ~np.isfinite(p).all(axis=1) | (p < 0).any(axis=1) | (np.abs(p.sum(axis=1) - 1) > 1e-4)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise OPEError(f"the policy's probabilities are not a distribution at {int(bad.sum())} rows of "
                       f"{where} (first at row {r}: {p[r].tolist()})")
    return p


@dataclass(frozen=True)
class Episodes:
    """The dataset's steps as [episode, step] arrays padded after each episode's end.

    After the end the reward is 0 and the weight keeps its last value: an ended episode stays in
    the weighted estimators' normalisers, as if it sat in an absorbing state.
    """

    rewards: np.ndarray  # [E, T] float64, 0 after the end
    mask: np.ndarray  # [E, T] bool, True on real steps
    rows: np.ndarray  # [E, T] int64 row of each step (0 after the end; use with mask)
    discount: np.ndarray  # [T] γ^t
    returns: np.ndarray  # [E] discounted return of each episode

    @property
    def num_episodes(self) -> int:
        return int(self.rewards.shape[0])

    def pad(self, per_row: np.ndarray, fill: float = 0.0) -> np.ndarray:
        out = np.asarray(per_row, dtype=np.float64)[self.rows]
        return np.where(self.mask, out, fill)

    def cumulative_log(self, log_ratios_per_row: np.ndarray) -> np.ndarray:
        """w[e, t] = exp Σ_{k ≤ t} log ρ[e, k]: the same product formed in log space, so that
        densities far below 1 in many dimensions never underflow before they are divided."""
        lr = np.where(self.mask, np.asarray(log_ratios_per_row, np.float64)[self.rows], 0.0)
        with np.errstate(over="ignore"):
            return np.exp(np.cumsum(lr, axis=1))  # +inf is reported by Inputs.overflow

    def cumulative(self, ratios_per_row: np.ndarray) -> np.ndarray:
        """w[e, t] = Π_{k ≤ t} ρ[e, k], carried unchanged after the end."""
        rho = np.where(self.mask, np.asarray(ratios_per_row, np.float64)[self.rows], 1.0)
        with np.errstate(over="ignore", invalid="ignore"):
            return np.cumprod(rho, axis=1)  # overflow is reported by Inputs.overflow, not hidden


def episodes_of(dataset: Dataset, gamma: float) -> Episodes:
    lengths = dataset.episode_lengths
    t = int(lengths.max())
    steps = np.arange(t)
    mask = steps[None, :] < lengths[:, None]
    rows = np.where(mask, dataset.episode_starts[:, None] + steps[None, :], 0)
    rewards = np.where(mask, dataset.rewards.astype(np.float64)[rows], 0.0)
    discount = gamma ** steps.astype(np.float64)
    return Episodes(rewards, mask, rows, discount, rewards @ discount)


def behavior_value(dataset: Dataset, gamma: float | None = None, *, bootstrap: int = DEFAULT_BOOTSTRAP,
                   confidence: float = DEFAULT_CONFIDENCE, seed: int = 0) -> Estimate:
    """The behaviour's own value: the mean discounted return of the logged episodes, on-policy."""
    g = dataset_gamma(dataset, gamma)
    returns = episodes_of(dataset, g).returns
    lo, hi, samples = bootstrap_interval(lambda c: c @ returns / len(returns), len(returns),
                                         float(returns.mean()), bootstrap=bootstrap, confidence=confidence,
                                         seed=seed)
    return Estimate("behavior", float(returns.mean()), lo, hi,
                    {"episodes": len(returns), "bootstrap": bootstrap, "confidence": confidence,
                     "interval": INTERVAL_WORDS,
                     "undiscounted_return": float(dataset.episode_returns.mean()), "gamma": g},
                    samples=samples)


def paired_gain(est: Estimate, base: Estimate, confidence: float) -> tuple[float, float, float] | None:
    """(estimate − base, and the percentile interval of that difference over the resamples both
    share) for two estimates of one part with one seed (their Estimate.samples), or None where
    either has no resamples or fewer than half of them are defined in both. A difference of two
    estimates on the same episodes varies less than either where they move together, as a model's
    estimate and the on-policy mean do."""
    if est.value is None or base.value is None or est.samples is None or base.samples is None:
        return None
    if len(est.samples) != len(base.samples) or len(est.samples) == 0:
        return None
    d = np.asarray(est.samples, np.float64) - np.asarray(base.samples, np.float64)
    if np.isfinite(d).sum() < 0.5 * len(d):
        return None
    lo, hi = percentile_interval(d, confidence)
    return est.value - base.value, lo, hi


def paired_bound(est: Estimate, base: Estimate, confidence: float) -> float | None:
    """The one-sided lower bound at `confidence` of est − base over the resamples both share:
    their difference's (1 − confidence) quantile, the lower end of paired_gain's interval at
    2·confidence − 1; None where paired_gain has none. "Beats it with 95 % confidence" is this
    bound above 0; the two-sided 95 % interval's lower end (the 2.5 % quantile) asks for 97.5 %."""
    found = paired_gain(est, base, 2 * confidence - 1)
    return None if found is None else found[1]


# ---------------------------------------------------------------------- bootstrap over episodes


def resample_counts(num_episodes: int, bootstrap: int, seed: int) -> np.ndarray:
    """[bootstrap, E] how often each episode appears in each resample (multinomial, seeded)."""
    rng = np.random.default_rng(seed)
    return rng.multinomial(num_episodes, np.full(num_episodes, 1.0 / num_episodes),
                           size=bootstrap).astype(np.float64)


INTERVALS = ("bca", "percentile")
DEFAULT_INTERVAL = "bca"
INTERVAL_WORDS = "BCa bootstrap over episodes"
JACKKNIFE_GROUPS = 100  # episodes are left out in this many groups for BCa's acceleration


def bootstrap_interval(values, num_episodes: int, point: float, *, bootstrap: int, confidence: float,
                       seed: int, kind: str = DEFAULT_INTERVAL) -> tuple[float | None, float | None, np.ndarray]:
    """A bootstrap interval over episodes for an estimator written as values(c [B, E]) -> [B], c
    each episode's multiplicity (c = 1: the estimate itself). Returns (lower, upper, samples).

    "bca": the bias-corrected and accelerated interval (Efron 1987), the acceleration from a
    jackknife that leaves out one of JACKKNIFE_GROUPS groups of episodes at a time; it corrects the
    percentile interval's undercoverage where the estimate's distribution is skewed (importance
    weights). "percentile": the plain percentile interval.
    """
    samples = np.asarray(values(resample_counts(num_episodes, bootstrap, seed)), np.float64)
    if kind == "percentile" or num_episodes < 2:  # one episode: nothing to leave out
        return (*percentile_interval(samples, confidence), samples)
    groups = np.random.default_rng(seed + 6151).permutation(num_episodes) % min(JACKKNIFE_GROUPS, num_episodes)
    g = int(groups.max()) + 1
    keep = (groups[None, :] != np.arange(g)[:, None]).astype(np.float64)
    keep *= num_episodes / keep.sum(axis=1, keepdims=True)  # every row sums to E, as a resample does
    jack = np.asarray(values(keep), np.float64)
    return (*bca_interval(point, samples, jack, confidence), samples)


def bca_interval(point: float, samples: np.ndarray, jack: np.ndarray,
                 confidence: float) -> tuple[float | None, float | None]:
    """BCa's adjusted percentiles of the bootstrap samples: z0 from the share of samples below the
    estimate, the acceleration from the jackknife values; undefined samples are left out, and the
    percentile interval stands in when the jackknife is undefined."""
    from statistics import NormalDist

    s = np.asarray(samples, np.float64)
    s = s[np.isfinite(s)]
    j = np.asarray(jack, np.float64)
    if len(s) == 0:
        return None, None
    if not np.isfinite(j).all() or not np.isfinite(point):
        return percentile_interval(s, confidence)
    norm = NormalDist()
    share = (np.sum(s < point) + 0.5 * np.sum(s == point)) / len(s)
    share = min(max(share, 0.5 / len(s)), 1 - 0.5 / len(s))
    z0 = norm.inv_cdf(share)
    d = j.mean() - j
    den = 6.0 * float(np.sum(d * d)) ** 1.5
    a = float(np.sum(d ** 3)) / den if den > 0 else 0.0
    alpha = 1.0 - confidence
    ends = []
    for q in (alpha / 2, 1 - alpha / 2):
        z = z0 + norm.inv_cdf(q)
        level = norm.cdf(z0 + z / (1 - a * z)) if 1 - a * z > 0 else (0.0 if q < 0.5 else 1.0)
        ends.append(float(np.quantile(s, min(max(level, 0.0), 1.0))))
    return ends[0], ends[1]


def percentile_interval(samples: np.ndarray, confidence: float) -> tuple[float | None, float | None]:
    """The percentile bootstrap interval; None when every resample was undefined."""
    s = np.asarray(samples, np.float64)
    s = s[np.isfinite(s)]
    if len(s) == 0:
        return None, None
    alpha = 1.0 - confidence
    return float(np.quantile(s, alpha / 2)), float(np.quantile(s, 1 - alpha / 2))


def effective_horizon(gamma: float, longest: int) -> int:
    """The steps that carry most of a discounted return, 1/(1 − γ), at most the longest episode
    (all of it for γ = 1)."""
    if gamma >= 1.0:
        return int(longest)
    return int(min(longest, max(1, np.ceil(1.0 / (1.0 - gamma)))))


def effective_sample_size(weights: np.ndarray) -> float | None:
    """(Σ w)² / Σ w² (Kong 1992): how many on-policy episodes the weights are worth."""
    w = np.asarray(weights, np.float64)
    if not np.isfinite(w).all():
        return None  # overflowed weights: reported as unsupported by the estimators
    with np.errstate(over="ignore"):
        sq = float(np.sum(w * w))
    if not np.isfinite(sq):
        return None
    return float(np.sum(w) ** 2 / sq) if sq > 0 else 0.0


def is_run(item) -> bool:
    """A tether.engine.Run, or the path of a run folder (what policies_of expands into policies)."""
    from tether.engine import Run

    return isinstance(item, (Run, str, os.PathLike))


def policies_of(runs, dataset: Dataset, stochastic: bool = False, smoothing: float | None = None):
    """(policies, names, algorithm names, (run, seed) per policy) of every seed of every run — a
    tether.engine.Run or a run folder's path — checked against the dataset. A name is the run's
    folder name (its algorithm's, for a run in memory) and the seed, `iql/seed0`; runs of one name
    are told apart by a suffix (`iql-2/seed0`), so every name is unique. A policy given as itself
    is kept, under its `name`."""
    from tether.engine import Run

    policies, names, kinds, sources, taken = [], [], [], [], {}
    for item in runs:
        if not is_run(item):
            policies.append(item)
            names.append(getattr(item, "name", f"policy {len(policies) - 1}"))
            kinds.append(None)
            sources.append(None)
            continue
        run = item if isinstance(item, Run) else Run.load(item)
        base = run.path.name if run.path is not None else run.algo.name
        taken[base] = taken.get(base, 0) + 1
        label = base if taken[base] == 1 else f"{base}-{taken[base]}"
        for p in run_policies(run, stochastic, dataset, smoothing):
            seed = run.seeds[p.index]
            policies.append(p)
            names.append(f"{label}/seed{seed}")
            kinds.append(run.algo.name)
            sources.append((run, seed))
    return policies, names, kinds, sources

