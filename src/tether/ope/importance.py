"""The importance-sampling family: trajectory-wise IS, per-decision IS, weighted IS and consistent
weighted per-decision IS (Precup, Sutton & Singh 2000; Thomas 2015, ch. 3), each with a percentile
bootstrap over episodes, the weights' effective sample size, and for IS a high-confidence lower
bound (Thomas, Theocharous & Ghavamzadeh 2015, "High Confidence Off-Policy Evaluation", Thm. 1).

Every estimator is written as a function of per-episode multiplicities c [B, E], so the point
estimate (c = 1) and all bootstrap resamples are one matrix product.
"""

from __future__ import annotations

import numpy as np

from tether.data.dataset import Dataset
from tether.ope.core import (
    DEFAULT_BOOTSTRAP,
    DEFAULT_CONFIDENCE,
    INTERVAL_WORDS,
    Estimate,
    Policy,
    bootstrap_interval,
    effective_horizon,
    effective_sample_size,
    value_range,
    vet,
)
from tether.ope.inputs import Inputs, prepare

LOW_ESS = 0.05  # an effective sample size below this share of the episodes: warn


def horizon_step(inp: Inputs) -> int:
    """The effective horizon of the episodes' discount (γ^t per step)."""
    d = inp.episodes.discount
    return effective_horizon(float(d[1]) if d.shape[0] > 1 else 0.0, d.shape[0])


def gate_ess(method: str, details: dict) -> float | None:
    """The effective sample size a weighted estimate rests on: the whole trajectories' weights
    for is and wis; for the per-decision ones (and DR, WDR), the cumulative weights at the
    effective horizon."""
    return details.get("ess" if method in ("is", "wis") else "ess_horizon")


def _safe_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0)


def is_values(inp: Inputs, c: np.ndarray) -> np.ndarray:
    """mean_e w_e G_e, with w_e the product of the episode's ratios."""
    return c @ (inp.trajectory_weights * inp.episodes.returns) / inp.episodes.num_episodes


def pdis_values(inp: Inputs, c: np.ndarray) -> np.ndarray:
    """mean_e Σ_t γ^t w_{0:t} r_t: each reward weighted only by the decisions before it."""
    ep = inp.episodes
    return c @ ((inp.weights * ep.rewards) @ ep.discount) / ep.num_episodes


def wis_values(inp: Inputs, c: np.ndarray) -> np.ndarray:
    """Σ_e w_e G_e / Σ_e w_e (NaN for a resample whose weights all vanish)."""
    w = inp.trajectory_weights
    with np.errstate(invalid="ignore", divide="ignore"):
        return (c @ (w * inp.episodes.returns)) / (c @ w)


def cwpdis_values(inp: Inputs, c: np.ndarray) -> np.ndarray:
    """Σ_t γ^t Σ_e w_{e,0:t} r_{e,t} / Σ_e w_{e,0:t}; a step where every weight vanished adds 0."""
    ep = inp.episodes
    num = c @ (inp.weights * ep.rewards)
    den = c @ inp.weights
    out = _safe_div(num, den) @ ep.discount
    out[(c @ inp.weights[:, 0]) <= 0] = np.nan
    return out


VALUES = {"is": is_values, "pdis": pdis_values, "wis": wis_values, "cwpdis": cwpdis_values}
NAMES = {"is": "trajectory-wise importance sampling", "pdis": "per-decision importance sampling",
         "wis": "weighted importance sampling", "cwpdis": "consistent weighted per-decision IS"}


def from_inputs(method: str, inp: Inputs, *, bootstrap: int = DEFAULT_BOOTSTRAP,
                confidence: float = DEFAULT_CONFIDENCE, seed: int = 0) -> Estimate:
    fn = VALUES[method]
    e = inp.episodes.num_episodes
    w = inp.trajectory_weights
    first = inp.weights[:, 0]
    details = {
        "behavior": inp.behavior.source,
        "ess": effective_sample_size(w),
        "ess_first_step": effective_sample_size(first),
        "ess_horizon": effective_sample_size(inp.weights[:, horizon_step(inp) - 1]),
        "episodes": e,
        "nonzero_weight_episodes": int((w > 0).sum()),
        "max_weight": float(w.max()) if np.isfinite(w).all() else None,
        "bootstrap": bootstrap,
        "confidence": confidence,
        "interval": f"{INTERVAL_WORDS}, {bootstrap} resamples",
        "overlap": inp.overlap,
    }
    if inp.policy_words:
        details["policy"] = inp.policy_words
    warnings = inp.warnings()
    if inp.overflow():
        details.update(ess=None, ess_first_step=None, ess_horizon=None, max_weight=None)
        return Estimate(method, None, None, None, details, warnings=warnings, unsupported=inp.overflow())
    if method in ("is", "wis") and not (w > 0).any():
        return Estimate(method, None, None, None, details, warnings=warnings, unsupported=(
            f"no overlap: every one of the {e} logged episodes {inp.vanished()}"))
    if method in ("pdis", "cwpdis") and not (first > 0).any():
        return Estimate(method, None, None, None, details, warnings=warnings, unsupported=(
            f"no overlap: the policy never takes the first logged action of any of the {e} episodes"))
    value = float(fn(inp, np.ones((1, e)))[0])
    lo, hi, samples = bootstrap_interval(lambda c: fn(inp, c), e, value, bootstrap=bootstrap,
                                         confidence=confidence, seed=seed)
    details["undefined_resamples"] = int((~np.isfinite(samples)).sum())  # every weight 0: left out
    details["ess_basis"] = gate_ess(method, details)
    ess = details["ess"]
    if ess is not None and ess < LOW_ESS * e:
        warnings.append(f"the weights' effective sample size is {ess:.3g} of {e} episodes: the estimate "
                        "rests on a few episodes and its interval understates the uncertainty")
    if method == "is":
        details["hcope"] = hcope_lower_bound(inp, 1.0 - confidence, seed=seed)
    vanished = ~(inp.weights > 0).any(axis=0) & inp.episodes.mask.any(axis=0)
    if vanished.any() and method in ("pdis", "cwpdis"):
        t = int(np.argmax(vanished))
        warnings.append(f"from step {t} on every logged episode has weight 0: rewards after it "
                        "count as 0, the data says nothing of the policy beyond")
    return vet(Estimate(method, value, lo, hi, details, warnings=warnings, samples=samples),
               value_range(inp.dataset, inp.gamma))


def estimate(policy: Policy, dataset: Dataset, method: str = "wis", *, gamma: float | None = None,
             behavior="auto", bootstrap: int = DEFAULT_BOOTSTRAP,
             confidence: float = DEFAULT_CONFIDENCE, seed: int = 0) -> Estimate:
    """One IS-family estimate: method is "is", "pdis", "wis" or "cwpdis"."""
    inp = prepare(policy, dataset, gamma=gamma, behavior=behavior, seed=seed)
    return from_inputs(method, inp, bootstrap=bootstrap, confidence=confidence, seed=seed)


# ---------------------------------------------------------------------- high-confidence bound


def return_range(inp: Inputs) -> tuple[float, float]:
    """Bounds on any episode's discounted return: rewards within the logged range, for at most
    the longest logged episode's number of steps."""
    r = inp.dataset.rewards
    horizon = float(inp.episodes.discount.sum())
    return min(0.0, float(r.min())) * horizon, max(0.0, float(r.max())) * horizon


def empirical_bernstein_lower(y: np.ndarray, c: float, delta: float) -> float:
    """Thomas et al. 2015, Thm. 1: with Y_i = min(X_i, c) ≥ 0, E[X] is at least this w.p. 1 − δ."""
    n = len(y)
    if n < 2:
        return 0.0
    s, s2 = float(y.sum()), float((y * y).sum())
    # (1/n)·sqrt(ln(2/δ)/(n−1) · Σ_ij (Y_i − Y_j)²), with Σ_ij (Y_i − Y_j)² = 2(n Σ Y² − (Σ Y)²)
    var_term = np.sqrt(max(0.0, 2.0 * np.log(2.0 / delta) * (n * s2 - s * s) / (n * n * (n - 1))))
    return s / n - 7.0 * c * np.log(2.0 / delta) / (3.0 * (n - 1)) - var_term


def hcope_lower_bound(inp: Inputs, delta: float, *, seed: int = 0, split: float = 0.05) -> dict:
    """A 1 − δ lower bound on the policy's value from trajectory-wise IS (valid without any
    assumption on the weights' tails; it assumes full support, like IS itself).

    Returns are shifted and scaled into [0, 1] by return_range, so X_i = w_i·Ĝ_i ≥ 0 with
    E[X] = (V − G_lo)/(G_hi − G_lo). The clipping threshold c is picked on a random `split` of the
    episodes (as in the paper), and the bound is computed on the rest.
    """
    lo, hi = return_range(inp)
    if hi <= lo:
        return {"lower": lo, "delta": delta, "note": "every return is the same"}
    x = inp.trajectory_weights * (inp.episodes.returns - lo) / (hi - lo)
    rng = np.random.default_rng(seed + 104_729)
    order = rng.permutation(len(x))
    n_pre = max(2, int(split * len(x)))
    pre, post = x[order[:n_pre]], x[order[n_pre:]]
    if len(post) < 2:
        return {"lower": lo, "delta": delta, "note": "too few episodes for a bound"}
    grid = np.unique(np.concatenate([np.quantile(pre, np.linspace(0.5, 1.0, 11)), [1.0, pre.max() + 1e-12]]))
    grid = grid[grid > 0]
    if len(grid) == 0:
        grid = np.array([1.0])

    def predicted(c):  # the paper's Eq. 5: the bound expected for the later part's size
        y = np.minimum(pre, c)
        m = len(post)
        sd = float(np.std(y, ddof=1)) if len(y) > 1 else 0.0
        return (y.mean() - 7 * c * np.log(2 / delta) / (3 * (m - 1))
                - np.sqrt(2 * np.log(2 / delta) / m) * sd)

    c = float(max(grid, key=predicted))
    bound = empirical_bernstein_lower(np.minimum(post, c), c, delta)
    return {"lower": float(lo + (hi - lo) * max(bound, 0.0)), "delta": delta, "clip_normalized": c,
            "return_range": [lo, hi], "episodes_for_clip": n_pre, "episodes_for_bound": len(post)}
