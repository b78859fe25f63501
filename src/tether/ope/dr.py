"""Doubly robust (Jiang & Li 2016, Eq. 7 unrolled) and weighted doubly robust (Thomas & Brunskill
2016, "Data-Efficient Off-Policy Policy Evaluation", Eq. 10) estimators with FQE as the model.

Per episode, DR = Σ_t γ^t [w_{0:t} (r_t − Q̂(s_t, a_t)) + w_{0:t−1} V̂(s_t)], V̂(s) = Σ_a π(a|s) Q̂(s, a),
w_{0:−1} = 1, averaged over episodes; WDR replaces w_{0:t}/E by w_{0:t}/Σ_e w_{e,0:t}. The model
is fixed while the episodes are resampled for the interval (its own error is not resampled).
For continuous actions the model is given as (Q̂(s_i, a_i), V̂(s_i)) per logged row, V̂ the mean of
Q̂ over actions sampled from the policy the weights are for.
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
    effective_sample_size,
    value_range,
    vet,
)
from tether.ope.importance import horizon_step
from tether.ope.inputs import Inputs, prepare


def _terms(inp: Inputs, q):
    """Padded [E, T] arrays of r − Q̂(s, a) and V̂(s) at every logged step (0 after the end).
    q: Q̂(s_i, ·) [N, n] for discrete actions, or the pair (Q̂(s_i, a_i) [N], V̂(s_i) [N])."""
    ds = inp.dataset
    if isinstance(q, tuple):
        q_logged, v = (np.asarray(x, np.float64) for x in q)
    else:
        q = np.asarray(q, np.float64)
        q_logged = q[np.arange(ds.num_steps), ds.actions]
        v = np.sum(inp.pi * q, axis=1)
    ep = inp.episodes
    return ep.rewards - ep.pad(q_logged), ep.pad(v)


def dr_values(inp: Inputs, q: np.ndarray, c: np.ndarray) -> np.ndarray:
    adv, v = _terms(inp, q)
    ep = inp.episodes
    per_episode = (inp.weights * adv + inp.previous_weights * v) @ ep.discount
    return c @ per_episode / ep.num_episodes


def wdr_values(inp: Inputs, q: np.ndarray, c: np.ndarray) -> np.ndarray:
    adv, v = _terms(inp, q)
    ep = inp.episodes
    w, w_prev = inp.weights, inp.previous_weights
    den = c @ w  # [B, T] Σ_e c_e w_{e,0:t}
    den_prev = np.concatenate([np.full((len(c), 1), float(ep.num_episodes)), den[:, :-1]], axis=1)
    # den_prev[:, 0] is Σ_e c_e · 1 = E for every resample
    first = np.divide(c @ (w * adv), den, out=np.zeros_like(den), where=den > 0)
    second = np.divide(c @ (w_prev * v), den_prev, out=np.zeros_like(den), where=den_prev > 0)
    out = (first + second) @ ep.discount
    out[(c @ w[:, 0]) <= 0] = np.nan
    return out


VALUES = {"dr": dr_values, "wdr": wdr_values}
NAMES = {"dr": "doubly robust (FQE model)", "wdr": "weighted doubly robust (FQE model)"}


def from_inputs(method: str, inp: Inputs, q: np.ndarray, *, bootstrap: int = DEFAULT_BOOTSTRAP,
                confidence: float = DEFAULT_CONFIDENCE, seed: int = 0, model_details=None) -> Estimate:
    fn = VALUES[method]
    e = inp.episodes.num_episodes
    details = {"behavior": inp.behavior.source, "model": "fqe", "model_details": model_details or {},
               "ess": effective_sample_size(inp.trajectory_weights), "episodes": e,
               "bootstrap": bootstrap, "confidence": confidence,
               "interval": f"{INTERVAL_WORDS}, {bootstrap} resamples, model fixed",
               "overlap": inp.overlap}
    if inp.policy_words:
        details["policy"] = inp.policy_words
    problem = inp.support_problem() or inp.overflow()
    if problem:
        details["ess"] = None
        return Estimate(method, None, None, None, details, unsupported=problem,
                        warnings=inp.behavior.warnings)
    if method == "wdr" and not (inp.weights[:, 0] > 0).any():
        return Estimate(method, None, None, None, details, warnings=inp.warnings(), unsupported=(
            f"no overlap: the policy never takes the first logged action of any of the {e} episodes"))
    value = float(fn(inp, q, np.ones((1, e)))[0])
    lo, hi, samples = bootstrap_interval(lambda c: fn(inp, q, c), e, value, bootstrap=bootstrap,
                                         confidence=confidence, seed=seed)
    details["undefined_resamples"] = int((~np.isfinite(samples)).sum())
    # its interval holds the model fixed: where the weights are thin the model carries the estimate
    # and the interval misses the model's error (benchmarks/results/ope-coverage: 0.33–0.81
    # coverage below the floor, 0.91–1.00 above it)
    details["ess_horizon"] = details["ess_basis"] = effective_sample_size(inp.weights[:, horizon_step(inp) - 1])
    return vet(Estimate(method, value, lo, hi, details, warnings=inp.warnings(), samples=samples),
               value_range(inp.dataset, inp.gamma))


def estimate(policy: Policy, dataset: Dataset, method: str = "wdr", *, q=None,
             gamma: float | None = None, behavior="auto", bootstrap: int = DEFAULT_BOOTSTRAP,
             confidence: float = DEFAULT_CONFIDENCE, seed: int = 0, fqe_steps: int = 20_000,
             fqe_config: dict | None = None) -> Estimate:
    """DR or WDR; q is Q̂(s_i, ·) at the dataset's observations [N, n] (continuous: the pair of
    Q̂ at the logged actions and V̂, [N] each), fitted by FQE if omitted."""
    inp = prepare(policy, dataset, gamma=gamma, behavior=behavior, seed=seed)
    model_details = {}
    if q is None:
        from tether.ope import fqe, fqe_continuous

        fitter = fqe.fit if dataset.discrete else fqe_continuous.fit
        fitted = fitter([policy], dataset, gamma=inp.gamma, steps=fqe_steps, seed=seed, config=fqe_config)
        q = fitted.q[0][0] if dataset.discrete else fitted.dr_model(0)
        model_details = {"steps": fqe_steps, "value": float(fitted.values(0)[0])}
    return from_inputs(method, inp, q, bootstrap=bootstrap, confidence=confidence, seed=seed,
                       model_details=model_details)
