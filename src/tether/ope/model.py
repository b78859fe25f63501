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

The counts are kept as the distinct (s, a, s') triples the data holds, so a bootstrap resample
costs a few bincounts and one [S, S] solve rather than an [S, A, S] table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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


class _Model:
    """The count MDP of the evaluated data, with the fallback's counts for the pairs it lacks."""

    def __init__(self, data: _Counts, fallback: _Counts | None, num_states: int, num_actions: int):
        self.data, self.fallback = data, fallback
        self.s_n, self.n_a = num_states, num_actions
        pairs = num_states * num_actions
        self.data_full = data.tally(np.ones(len(data.starts)), pairs)
        self.fallback_full = None if fallback is None else fallback.tally(np.ones(len(fallback.starts)), pairs)

    def solve(self, pi: np.ndarray, gamma: float, weight: np.ndarray, fallback_weight: np.ndarray | None,
              visits: bool = False):
        """(value, the pairs the policy reaches that no count shows [S, A], expected visits per
        episode to pairs counted from the fallback, where `visits`), or value None where the solve
        is singular.
        Each pair is counted from the first of: this resample of the data, the whole data, this
        resample of the fallback, the whole fallback, that shows it (a rare pair a resample happens
        to miss keeps the full data's estimate rather than making the resample undefined)."""
        s_n, n_a = self.s_n, self.n_a
        pairs = s_n * n_a
        layers = [(self.data, *self.data.tally(weight, pairs)), (self.data, *self.data_full)]
        if self.fallback is not None:
            layers += [(self.fallback, *self.fallback.tally(fallback_weight, pairs)), (self.fallback, *self.fallback_full)]
        used = np.zeros(pairs, bool)
        n_sa, r_sum = np.zeros(pairs), np.zeros(pairs)
        from_fallback = np.zeros(pairs, bool)
        p_flat = pi.reshape(-1)
        p_pi = np.zeros(s_n * s_n)
        for i, (counts, pair_n, pair_r, triple_n) in enumerate(layers):
            mine = ~used & (pair_n > 0)
            n_sa[mine], r_sum[mine] = pair_n[mine], pair_r[mine]
            used |= mine
            if i >= 2:
                from_fallback |= mine
            k = mine[counts.triple_pair] & (counts.triple_next < s_n)
            tp = counts.triple_pair[k]
            p_pi += np.bincount((tp // n_a) * s_n + counts.triple_next[k], weights=p_flat[tp] * triple_n[k] / pair_n[tp],
                                minlength=s_n * s_n)
        R = np.divide(r_sum, n_sa, out=np.zeros(pairs), where=used).reshape(s_n, n_a)
        p_pi = p_pi.reshape(s_n, s_n)
        mu = np.bincount(self.data.starts, weights=weight, minlength=s_n) / weight.sum()
        reach = _reachable(p_pi > 0, mu > 0)
        unseen = reach[:, None] & (pi > 0) & ~used.reshape(s_n, n_a)
        if unseen.any():
            return None, unseen, 0.0
        live = np.flatnonzero(reach)  # closed under the policy's transitions: the rest cannot matter
        p_live, r_live, mu_live = p_pi[np.ix_(live, live)], np.sum(pi * R, axis=1)[live], mu[live]
        if gamma >= 1:  # states that can never end keep their mass forever: with no reward there it
            # earns nothing (a pair whose few transitions all return to its state); with one, no value
            ends = _reachable(p_live.T > 0, p_live.sum(axis=1) < 1 - 1e-12)
            if np.any(r_live[~ends] != 0):
                return None, unseen, 0.0
            p_live, r_live, mu_live = p_live[np.ix_(ends, ends)], r_live[ends], mu_live[ends]
            live = live[ends]
        a = np.eye(len(live)) - gamma * p_live
        try:
            v = np.linalg.solve(a, r_live)
            on_fallback = 0.0
            if visits and from_fallback.any():
                on_fallback = float(np.linalg.solve(a.T, mu_live) @ np.sum(pi * from_fallback.reshape(s_n, n_a), axis=1)[live])
        except np.linalg.LinAlgError:
            return None, unseen, 0.0
        return float(mu_live @ v), unseen, on_fallback


def _reachable(step: np.ndarray, start: np.ndarray) -> np.ndarray:
    reach = start.copy()
    while True:
        new = reach | (reach @ step)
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


_PREPARED: list = []  # the last (dataset, fallback, max_states, prepared): evaluate asks once per policy


def _prepare(dataset: Dataset, fallback: Dataset | None, max_states: int):
    """(observations, _Model) of the data and its fallback, or None where either is not tabular;
    the last one is kept, so the policies of one evaluation share it."""
    if _PREPARED and _PREPARED[0][0] is dataset and _PREPARED[0][1] is fallback and _PREPARED[0][2] == max_states:
        return _PREPARED[0][3]
    shared = _shared_states(dataset, fallback, max_states)
    prepared = None
    if shared is not None:
        obs, (states, nexts), other = shared
        data = _Counts.of(dataset, states, nexts, len(obs))
        fb = None if other is None else _Counts.of(fallback, *other, len(obs))
        prepared = obs, _Model(data, fb, len(obs), dataset.action_space.n)
    _PREPARED[:] = [(dataset, fallback, max_states, prepared)]
    return prepared


def estimate(policy: Policy, dataset: Dataset, *, gamma: float | None = None,
             bootstrap: int = DEFAULT_BOOTSTRAP, confidence: float = DEFAULT_CONFIDENCE, seed: int = 0,
             max_states: int = MAX_TABULAR_STATES, fallback: Dataset | None = None) -> Estimate:
    """The count-based model's value of the policy, and a percentile bootstrap over episodes (of
    `fallback` too, where given: its counts stand in for the pairs `dataset` never shows)."""
    check_policy(policy, dataset)
    g = dataset_gamma(dataset, gamma)
    prepared = _prepare(dataset, fallback, max_states)
    if prepared is None:
        which = dataset.origin if tabular_states(dataset, max_states) is None else fallback.origin
        raise OPEError(f"the model estimator needs tabular data: {which} has more than "
                       f"{max_states} distinct observations (or hardly any repeat)")
    obs, m = prepared
    data, fb = m.data, m.fallback
    s_n, n_a = len(obs), dataset.action_space.n
    pi = policy_probs(policy, obs, dataset.origin)
    e = dataset.num_episodes
    fb_ones = None if fb is None else np.ones(fallback.num_episodes)
    value, unseen, on_fallback = m.solve(pi, g, np.ones(e), fb_ones, visits=True)
    seen = np.bincount(data.row_pair, minlength=s_n * n_a) > 0
    details = {"states": s_n, "pairs_logged": int(seen.sum()), "bootstrap": bootstrap, "confidence": confidence,
               "interval": f"percentile bootstrap over episodes, {bootstrap} resamples, the model refitted on each"}
    if fb is not None:
        details.update(fallback=fallback.origin, fallback_visits=on_fallback,
                       interval=details["interval"] + " (the fallback's episodes resampled too)")
    if unseen.any():
        pairs = [(int(s), int(a)) for s, a in zip(*np.nonzero(unseen), strict=True)]
        shown = ", ".join(f"(observation {obs[s].tolist()}, action {a})" for s, a in pairs[:3])
        where = "the data never shows" if fb is None else "neither the data nor its fallback shows"
        return Estimate.refused("model", f"the policy reaches {len(pairs)} state-action pairs {where}: "
                                f"{shown}{' ...' if len(pairs) > 3 else ''}", **details, unseen_pairs=pairs)
    if value is None:
        return Estimate.refused("model", f"the model's policy evaluation is singular on {dataset.origin} (γ = 1 "
                                "and a loop of the counted transitions that never ends but earns rewards)",
                                **details)
    counts = resample_counts(e, bootstrap, seed)
    fb_counts = None if fb is None else resample_counts(fallback.num_episodes, bootstrap, seed + FALLBACK_SEED)
    samples = np.full(bootstrap, np.nan)
    for b, c in enumerate(counts):
        v, _, _ = m.solve(pi, g, c, None if fb is None else fb_counts[b])
        if v is not None:  # None: the resample lacks a pair the policy needs, or loops: left out
            samples[b] = v
    lo, hi = percentile_interval(samples, confidence)
    details["undefined_resamples"] = int(np.isnan(samples).sum())
    return vet(Estimate("model", value, lo, hi, details, samples=samples), value_range(dataset, g))
