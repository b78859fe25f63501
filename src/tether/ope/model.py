"""The exact model-based estimator for tabular data: count the transitions into an MDP
(P̂(s'|s, a) = n(s, a, s')/n(s, a), R̂(s, a) the mean reward, terminal steps leaving the chain),
and solve (I − γ P̂_π) V = R̂_π for the policy's value from the logged initial states. With γ = 1,
states from which the counted transitions never end (a pair whose few logged transitions all return
to its state) hold their mass forever and earn their rewards: none makes their value 0, any other
makes the value undefined (refused).

A policy that can reach, from the logged initial states, a state-action pair the data never shows
is refused: the counts say nothing about it. With a `fallback` dataset (tether fit passes the
training part when it estimates on a held-out part), such a pair's transitions and reward are
counted from the fallback instead, and only a pair neither shows is refused. The held-out part
alone decides every pair it shows; the details say how much of the policy's path rests on the
fallback's counts (`fallback_visits`: the expected, discounted visits per episode to pairs counted
from the fallback). The interval resamples the episodes of both.

The counts are kept as the distinct (s, a, s') triples the data holds, and each bootstrap
resample's model is counted once for all the policies estimated together (estimate_many); a
policy's value is then one dense solve over the states it reaches (on ICU-Sepsis about 700 states,
7 ms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from tether.data.dataset import Dataset
from tether.ope.behavior import MAX_TABULAR_STATES, TabularStates, tabular_states
from tether.ope.core import (
    DEFAULT_BOOTSTRAP,
    DEFAULT_CONFIDENCE,
    Estimate,
    OPEError,
    Policy,
    check_policy,
    dataset_gamma,
    percentile_interval,
    policy_probs,
    resample_counts,
    value_range,
    vet,
)

FALLBACK_SEED = 104_729  # added to the seed for the resamples of the fallback's episodes
MAX_UNSEEN_VISITS = 0.01  # expected visits per episode to unshown pairs a pessimistic fill may carry


@dataclass
class _Counts:
    """One dataset's transitions over shared state indices, as distinct triples."""

    row_pair: np.ndarray  # [N] s·A + a of each row
    row_triple: np.ndarray  # [N] the row's triple
    triple_pair: np.ndarray  # [K] s·A + a
    triple_next: np.ndarray  # [K] s', num_states where the episode ended
    rewards: np.ndarray  # [N]
    starts: np.ndarray  # [E] the initial state of each episode
    lengths: np.ndarray  # [E]

    @classmethod
    def of(cls, dataset: Dataset, states: np.ndarray, next_states: np.ndarray, num_states: int) -> _Counts:
        n_a = dataset.action_space.n
        pair = states * n_a + dataset.actions.astype(np.int64)
        nxt = np.where(next_states >= 0, next_states, num_states)
        keys, row_triple = np.unique(pair * (num_states + 1) + nxt, return_inverse=True)
        return cls(pair, row_triple.reshape(-1), keys // (num_states + 1), keys % (num_states + 1),
                   np.asarray(dataset.rewards, np.float64), states[dataset.episode_starts],
                   np.asarray(dataset.episode_lengths))

    def tally(self, episode_weight: np.ndarray, num_pairs: int):
        """(n(s, a) [S·A], Σ reward [S·A], n per triple [K]) with each episode counted that often."""
        w = np.repeat(episode_weight, self.lengths)
        n_sa = np.bincount(self.row_pair, weights=w, minlength=num_pairs)
        r_sum = np.bincount(self.row_pair, weights=w * self.rewards, minlength=num_pairs)
        return n_sa, r_sum, np.bincount(self.row_triple, weights=w, minlength=len(self.triple_pair))


@dataclass
class _Fitted:
    """One count MDP (of the data, or of one resample): P as triples, R, which pairs it knows."""

    used: np.ndarray  # [S, A] the pairs some count shows
    from_fallback: np.ndarray  # [S, A] those counted from the fallback
    R: np.ndarray  # [S, A]
    state: np.ndarray  # [K'] s of each triple that stays in the chain
    pair: np.ndarray  # [K'] s·A + a
    next: np.ndarray  # [K'] s'
    prob: np.ndarray  # [K'] P̂(s'|s, a)
    mu: np.ndarray  # [S] the initial states' distribution


class _Model:
    """The count MDP of the evaluated data, with the fallback's counts for the pairs it lacks."""

    def __init__(self, data: _Counts, fallback: _Counts | None, num_states: int, num_actions: int):
        self.data, self.fallback = data, fallback
        self.s_n, self.n_a = num_states, num_actions
        pairs = num_states * num_actions
        self.data_full = data.tally(np.ones(len(data.starts)), pairs)
        self.fallback_full = None if fallback is None else fallback.tally(np.ones(len(fallback.starts)), pairs)

    def fit(self, weight: np.ndarray, fallback_weight: np.ndarray | None) -> _Fitted:
        """The model with the data's episodes counted `weight` times (the fallback's
        `fallback_weight`). Each pair is counted from the first of: this resample of the data,
        the whole data, this resample of the fallback, the whole fallback, that shows it (a rare
        pair a resample happens to miss keeps the full data's estimate rather than making the
        resample undefined)."""
        s_n, n_a = self.s_n, self.n_a
        pairs = s_n * n_a
        layers = [(self.data, *self.data.tally(weight, pairs)), (self.data, *self.data_full)]
        if self.fallback is not None:
            layers += [(self.fallback, *self.fallback.tally(fallback_weight, pairs)),
                       (self.fallback, *self.fallback_full)]
        used, from_fallback = np.zeros(pairs, bool), np.zeros(pairs, bool)
        n_sa, r_sum = np.zeros(pairs), np.zeros(pairs)
        pair, nxt, prob = [], [], []
        for i, (counts, pair_n, pair_r, triple_n) in enumerate(layers):
            mine = ~used & (pair_n > 0)
            n_sa[mine], r_sum[mine] = pair_n[mine], pair_r[mine]
            used |= mine
            if i >= 2:
                from_fallback |= mine
            k = mine[counts.triple_pair] & (counts.triple_next < s_n) & (triple_n > 0)
            tp = counts.triple_pair[k]
            pair.append(tp)
            nxt.append(counts.triple_next[k])
            prob.append(triple_n[k] / pair_n[tp])
        R = np.divide(r_sum, n_sa, out=np.zeros(pairs), where=used).reshape(s_n, n_a)
        pair = np.concatenate(pair)
        mu = np.bincount(self.data.starts, weights=weight, minlength=s_n) / weight.sum()
        return _Fitted(used.reshape(s_n, n_a), from_fallback.reshape(s_n, n_a), R, pair // n_a, pair,
                       np.concatenate(nxt), np.concatenate(prob), mu)


def _value(f: _Fitted, pi: np.ndarray, gamma: float, worst: float | None = None, visits: bool = False):
    """(the policy's value in the model, the pairs it reaches that no count shows [S, A], and
    where `visits` its expected discounted visits per episode to pairs counted from the fallback
    and to pairs no count shows, {"fallback": .., "unseen": .., "all": to any pair}); value None
    where there is none. `worst` (a value): a pair no count shows ends the episode with that return
    instead of making the value undefined. With γ = 1, states from which the counted transitions
    never end hold their mass forever: with no reward there it earns nothing (a pair whose few
    logged transitions all return to its state); with one, the value is undefined."""
    s_n = len(f.mu)
    P = sp.csr_matrix((pi.reshape(-1)[f.pair] * f.prob, (f.state, f.next)), shape=(s_n, s_n))
    reach = _reachable(P.T, f.mu > 0)
    unseen = reach[:, None] & (pi > 0) & ~f.used
    if unseen.any() and worst is None:
        return None, unseen, {}
    r = np.sum(pi * np.where(unseen, 0.0 if worst is None else worst, f.R), axis=1)
    keep = reach
    if gamma >= 1:
        leaves = np.asarray(P.sum(axis=1)).reshape(-1) < 1 - 1e-12
        ends = _reachable(P, leaves)
        if np.any(r[reach & ~ends] != 0):
            return None, unseen, {}
        keep = reach & ends
    idx = np.flatnonzero(keep)
    a = np.eye(len(idx)) - gamma * P[idx][:, idx].toarray()
    try:
        value = float(f.mu[idx] @ np.linalg.solve(a, r[idx]))
        seen = {}
        if visits:
            d = np.linalg.solve(a.T, f.mu[idx])
            seen = {k: float(d @ np.sum(pi * which, axis=1)[idx])
                    for k, which in (("fallback", f.from_fallback), ("unseen", unseen))}
            seen["all"] = float(d.sum())
    except np.linalg.LinAlgError:
        return None, unseen, {}
    return value, unseen, seen


def _reachable(step, start: np.ndarray) -> np.ndarray:
    """The states reached from `start` along step's non-zeros, step[j, i] > 0 for i -> j
    (a sparse matrix: the transposed transitions for forward reach, the transitions for backward)."""
    reach = start.copy()
    while True:
        new = reach | (step @ reach.astype(np.float64) > 0)
        if (new == reach).all():
            return reach
        reach = new


def _shared_states(dataset: Dataset, fallback: Dataset | None, max_states: int):
    """(observations [S, d], states and next states of dataset, of fallback or None) over the
    distinct observations of both; None where either is not tabular."""
    tab = tabular_states(dataset, max_states)
    if tab is None:
        return None
    if fallback is None:
        return tab.observations, (tab.states, tab.next_states), None
    other = tabular_states(fallback, max_states)
    if other is None:
        return None
    obs, inverse = np.unique(np.concatenate([tab.observations, other.observations]), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    if len(obs) > max_states:
        return None
    mine, theirs = inverse[:tab.num_states], inverse[tab.num_states:]

    def mapped(t: TabularStates, to: np.ndarray):
        return to[t.states], np.where(t.next_states >= 0, to[np.maximum(t.next_states, 0)], -1)

    return obs, mapped(tab, mine), mapped(other, theirs)


def estimate_many(policies: list[Policy], dataset: Dataset, *, gamma: float | None = None,
                  bootstrap: int = DEFAULT_BOOTSTRAP, confidence: float = DEFAULT_CONFIDENCE, seed: int = 0,
                  max_states: int = MAX_TABULAR_STATES, fallback: Dataset | None = None,
                  unseen: str = "refuse", max_unseen: float = MAX_UNSEEN_VISITS) -> list[Estimate]:
    """The count-based model's value of each policy, and a percentile bootstrap over episodes (of
    `fallback` too, where given: its counts stand in for the pairs `dataset` never shows). Every
    resample's model is counted once for all the policies. unseen="worst": a pair neither shows
    ends its episode with the lowest value the rewards allow (a pessimistic estimate, its
    interval too), as long as the policy's expected visits to such pairs stay at most
    `max_unseen` (MAX_UNSEEN_VISITS) per episode (details["unseen_visits"]); "refuse" (default): any such pair
    refuses the estimate."""
    if unseen not in ("refuse", "worst"):
        raise OPEError(f"unseen must be refuse or worst, got {unseen!r}")
    for policy in policies:
        check_policy(policy, dataset)
    g = dataset_gamma(dataset, gamma)
    shared = _shared_states(dataset, fallback, max_states)
    if shared is None:
        which = dataset.origin if tabular_states(dataset, max_states) is None else fallback.origin
        raise OPEError(f"the model estimator needs tabular data: {which} has more than "
                       f"{max_states} distinct observations (or hardly any repeat)")
    obs, (states, nexts), other = shared
    s_n = len(obs)
    data = _Counts.of(dataset, states, nexts, s_n)
    fb = None if other is None else _Counts.of(fallback, *other, s_n)
    m = _Model(data, fb, s_n, dataset.action_space.n)
    pis = [policy_probs(p, obs, dataset.origin) for p in policies]
    e = dataset.num_episodes
    whole = m.fit(np.ones(e), None if fb is None else np.ones(fallback.num_episodes))
    details = {"states": s_n, "pairs_logged": int((m.data_full[0] > 0).sum()), "bootstrap": bootstrap,
               "confidence": confidence,
               "interval": f"percentile bootstrap over episodes, {bootstrap} resamples, the model refitted on each"
                           + ("" if fb is None else " (the fallback's episodes resampled too)")}
    out, points = [], []
    allowed = value_range(dataset, g)
    lowest = allowed[0]
    worst = lowest if unseen == "worst" else None  # every resample knows the same pairs as the whole (fit's layers)
    for pi in pis:
        value, missing, seen = _value(whole, pi, g, worst=worst, visits=True)
        mine = dict(details)
        if fb is not None and "fallback" in seen:
            mine.update(fallback=fallback.origin, fallback_visits=seen["fallback"], visits=seen["all"])
        if missing.any() and worst is not None:
            mine.update(unseen_visits=seen["unseen"], unseen_value=lowest, unseen_pairs=int(missing.sum()))
            if seen["unseen"] <= max_unseen:  # priced at the worst: nothing left to refuse
                missing = np.zeros_like(missing)
        if missing.any():
            pairs = [(int(s), int(a)) for s, a in zip(*np.nonzero(missing), strict=True)]
            shown = ", ".join(f"(observation {obs[s].tolist()}, action {a})" for s, a in pairs[:3])
            where = "the data never shows" if fb is None else "neither the data nor its fallback shows"
            many = (f" ({mine['unseen_visits']:.3g} visits per episode, more than the {max_unseen:g} "
                    "a pessimistic fill may carry)") if "unseen_visits" in mine else ""
            out.append(Estimate.refused("model", f"the policy reaches {len(pairs)} state-action pairs {where}{many}: "
                                        f"{shown}{' ...' if len(pairs) > 3 else ''}", **{**mine, "unseen_pairs": pairs}))
        elif value is None:
            out.append(Estimate.refused("model", f"the model's policy evaluation is singular on {dataset.origin} "
                                        "(γ = 1 and a loop of the counted transitions that never ends but "
                                        "earns rewards)", **mine))
        else:
            out.append(None)
        points.append((value, mine))
    live = [i for i, est in enumerate(out) if est is None]
    samples = np.full((len(pis), bootstrap), np.nan)
    if live:
        counts = resample_counts(e, bootstrap, seed)
        fb_counts = None if fb is None else resample_counts(fallback.num_episodes, bootstrap, seed + FALLBACK_SEED)
        for b, c in enumerate(counts):
            fitted = m.fit(c, None if fb is None else fb_counts[b])
            for i in live:  # None: the resample lacks a pair the policy needs, or loops: left out
                v, _, _ = _value(fitted, pis[i], g, worst=worst)
                if v is not None:
                    samples[i, b] = v
    for i in live:
        value, mine = points[i]
        lo, hi = percentile_interval(samples[i], confidence)
        mine["undefined_resamples"] = int(np.isnan(samples[i]).sum())
        out[i] = vet(Estimate("model", value, lo, hi, mine, samples=samples[i]), allowed)
    return out


def estimate(policy: Policy, dataset: Dataset, **kwargs) -> Estimate:
    """One policy's estimate_many."""
    return estimate_many([policy], dataset, **kwargs)[0]
