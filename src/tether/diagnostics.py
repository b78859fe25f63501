"""Extrapolation-error monitors and the divergence alarm.

After every chunk the engine measures each seed on a fixed probe of dataset states, through the
algorithm's own `q_values` and `act` (nothing algorithm-specific):

- `q_above_bound`, `q_below_bound`: share of the probe's Q-values (every action) outside the value
  bound [r_min/(1−γ), r_max/(1−γ)] of the dataset's rewards, widened by BOUND_MARGIN of its width;
- `ood_gap`: mean over probe states of max Q over the actions not logged there minus Q at the logged
  one; `probe_q_data`, `probe_q_ood` are its two terms. Continuous algorithms with `q_at`: the
  actions not logged are RANDOM_ACTIONS fixed uniform actions per probe state and the policy's
  own, and the bound shares count Q at all of them and at the logged one;
- `overestimation`: Q at the logged (s, a) minus the discounted return the data actually shows from
  there, over probe steps whose return is known (episodes that terminate, or timeout episodes where
  γ^(steps left) ≤ RETURN_TAIL);
- `policy_unsupported` (discrete): share of probe states where the policy picks an action taken in
  under RARE_SHARE of the NEIGHBOURS nearest logged steps; `policy_distance` (continuous): distance
  from the policy's action to the nearest action logged at those neighbours, per unit of action range.

The alarm (documented in README, "Diagnostics"): a seed's alarm fires at the first check where
(0) any of its metrics — a loss, a Q, a measurement — is NaN or infinite (`non_finite`), whatever
the value bound says (a NaN compares false with it, so (a) would never see it), or
(a) more than ALARM_BOUND_SHARE of its probe Q-values lie above the bound — the max in the backup
copies overestimates forward, so they are the failure; values below the bound are reported, not
alarmed — or (b) its OOD gap has grown for a sustained stretch: over the last GAP_WINDOW checks it
rose at all but at most one of the steps between them, by more than GAP_RISE of the bound's width
in all, and stands above GAP_RISE of the width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tether.algos.core import Algorithm, Spec, ood_q, take
from tether.data.audit import (
    NEIGHBOURS,
    RARE_SHARE,
    dataset_gamma,
    neighbour_action_shares,
    neighbours,
    value_range,
)
from tether.data.dataset import Dataset

PROBE_STATES = 1024
RETURN_TAIL = 0.01
BOUND_MARGIN = 0.05
ALARM_BOUND_SHARE = 0.01
GAP_WINDOW = 5
GAP_RISE = 0.10
RANDOM_ACTIONS = 10  # continuous: uniform actions per probe state at which Q is measured
KEYS = ("q_above_bound", "q_below_bound", "ood_gap", "probe_q_data", "probe_q_ood", "q_max",
        "overestimation", "policy_unsupported", "policy_distance")


class Probe(NamedTuple):
    """The probe states as the device holds them."""

    observations: jax.Array  # [P, obs_dim]
    actions: jax.Array  # [P] or [P, act_dim]: the logged actions
    returns: jax.Array  # [P]: discounted return observed from the step (0 where unknown)
    has_return: jax.Array  # [P] float32: 1 where the return is known
    support: jax.Array  # discrete: [P, n] neighbour action shares; continuous: [P, k, act_dim]


def discounted_returns(ds: Dataset, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Per step, the discounted return to the episode's end, and whether it is the whole return:
    true in terminating episodes, and in cut ones where γ^(steps left) ≤ RETURN_TAIL."""
    known = np.zeros(ds.num_steps, dtype=bool)
    for start, end in zip(ds.episode_starts, ds.episode_ends, strict=True):
        left = np.arange(end - start, 0, -1)
        known[start:end] = True if ds.terminals[end - 1] else gamma ** left <= RETURN_TAIL
    return ds.returns_to_go(gamma), known


def _probe_rows(num_steps: int, size: int) -> np.ndarray:
    # fixed and evenly spread: every run on a dataset is measured on the same states
    return np.unique(np.linspace(0, num_steps - 1, min(size, num_steps)).round().astype(np.int64))


@dataclass
class Monitor:
    """Measures every seed's state on the probe; `check(states) -> {key: [S] array}`."""

    bound: tuple[float, float]
    info: dict
    check: callable = field(repr=False)

    @property
    def scale(self) -> float:
        return bound_scale(self.bound)


def bound_scale(bound) -> float:
    lo, hi = bound
    width = hi - lo
    return float(width if np.isfinite(width) and width > 0 else max(abs(lo), abs(hi), 1.0))


def make_monitor(algorithm: Algorithm, cfg, spec: Spec, ds: Dataset, size: int = PROBE_STATES,
                 k: int = NEIGHBOURS, whole=None) -> Monitor:
    """The monitor of a run on `ds`; `whole`: the streamed dataset `ds` is a sample of, whose
    rewards and episode lengths set the value bound."""
    gamma = float(getattr(cfg, "gamma", dataset_gamma(ds)))
    if whole is not None:
        r_min, r_max = float(whole.stats.rewards.min), float(whole.stats.rewards.max)
        horizon = int(whole.episode_lengths.max())
    else:
        r_min, r_max, horizon = float(ds.rewards.min()), float(ds.rewards.max()), int(ds.episode_lengths.max())
    bound = value_range(r_min, r_max, gamma, horizon=horizon)
    rows = _probe_rows(ds.num_steps, size)
    returns, known = discounted_returns(ds, gamma)
    if ds.discrete:
        support = neighbour_action_shares(ds, rows, k).astype(np.float32)
    else:
        support = ds.actions[neighbours(ds, rows, k)].astype(np.float32)
    probe = Probe(jnp.asarray(ds.observations[rows]),
                  jnp.asarray(ds.actions[rows].astype(np.int32 if ds.discrete else np.float32)),
                  jnp.asarray(returns[rows].astype(np.float32)),
                  jnp.asarray(known[rows].astype(np.float32)), jnp.asarray(support))
    margin = BOUND_MARGIN * bound_scale(bound)
    limits = (jnp.float32(bound[0] - margin), jnp.float32(bound[1] + margin))  # a Q outside is off the bound
    if ds.discrete:
        width = random_acts = jnp.zeros(())
    else:
        low, high = np.asarray(ds.action_space.low), np.asarray(ds.action_space.high)
        width = jnp.asarray(high - low, jnp.float32)
        random_acts = jnp.asarray(np.random.default_rng(0).uniform(
            low, high, (RANDOM_ACTIONS, len(rows), ds.action_space.dim)).astype(np.float32))
    measure = _checker(algorithm, cfg, spec)

    def check(states):
        return measure(states, probe, limits, width, random_acts)

    info = {
        "bound": list(bound),
        "gamma": gamma,
        "probe_states": int(len(rows)),
        "probe_returns_known": int(known[rows].sum()),
        "neighbours": int(min(k, ds.num_steps)),
        "rule": ALARM_RULE,
    }
    return Monitor(bound, info, lambda states: {key: np.asarray(v) for key, v in check(states).items()})


@lru_cache(maxsize=64)
def _checker(algorithm: Algorithm, cfg, spec: Spec):
    """The jitted measurement of every seed's state on a probe; the probe and the bound are
    arguments, so one compile serves every run of an (algorithm, config, spec)."""
    discrete = spec.action_space.kind == "discrete"

    def measure(state, probe: Probe, limits, width, random_acts):
        below, above = limits

        def q_report(q_log, q_other, q_all):  # q_all: every Q measured, for the bound shares
            n_known = jnp.maximum(probe.has_return.sum(), 1.0)
            return dict(
                q_above_bound=jnp.mean(q_all > above), q_below_bound=jnp.mean(q_all < below),
                ood_gap=jnp.mean(q_other - q_log), probe_q_data=q_log.mean(), probe_q_ood=q_other.mean(),
                q_max=q_all.max(),
                overestimation=jnp.sum((q_log - probe.returns) * probe.has_return) / n_known,
            )

        out = {}
        if algorithm.values and discrete:
            q = algorithm.q_table(state, probe.observations, cfg, spec)
            out.update(q_report(take(q, probe.actions), ood_q(q, probe.actions), q))
        a = algorithm.greedy(state, probe.observations, cfg, spec)
        if algorithm.values and not discrete:
            def q_of(actions):
                return algorithm.q(state, probe.observations, actions, cfg, spec)
            # one random action set at a time (lax.map): vmapped, the R sets' activations were held
            # at once, 50 MB above the process at every check on a 256×256 critic
            q_other = jnp.concatenate([jax.lax.map(q_of, random_acts), q_of(a)[None]])  # [R + 1, P]
            q_log = q_of(probe.actions)
            out.update(q_report(q_log, q_other.max(axis=0), jnp.concatenate([q_other, q_log[None]])))
        if discrete:
            share = take(probe.support, a.astype(jnp.int32))
            out["policy_unsupported"] = jnp.mean(share < RARE_SHARE)
        else:
            d = jnp.linalg.norm((a[:, None, :] - probe.support) / width, axis=-1) / np.sqrt(width.shape[0])
            out["policy_distance"] = d.min(axis=1).mean()
        return out

    return jax.jit(jax.vmap(measure, in_axes=(0, None, None, None, None)))


ALARM_RULE = (
    "fires at the first check where a loss, Q or other metric is NaN or infinite, where more than"
    f" {100 * ALARM_BOUND_SHARE:g}% of the probe's Q-values lie "
    f"above the value bound r_max/(1−γ) (plus {100 * BOUND_MARGIN:g}% of its width), or where the OOD gap "
    f"(max Q at unlogged actions − Q at the logged one) rose at {GAP_WINDOW - 2} or more of the last "
    f"{GAP_WINDOW - 1} steps between checks, by over {100 * GAP_RISE:g}% of the bound's width in all, and "
    f"exceeds {100 * GAP_RISE:g}% of that width"
)
# −inf by construction where a state has no other action than the logged one (Discrete(1))
NO_OTHER_ACTION = ("q_ood", "probe_q_ood", "ood_gap")


def non_finite(line: dict) -> str | None:
    """'non-finite metrics: loss nan, q_data inf' for the metrics of a line that are NaN or
    infinite, or None: a divergence whatever the value bound says."""
    bad = [f"{k} {v}" for k, v in line.items()
           if k not in ("step", "seed") and isinstance(v, (int, float)) and not isinstance(v, bool)
           and not math.isfinite(v) and not (v == -math.inf and k in NO_OTHER_ACTION)]
    if not bad:
        return None
    return f"non-finite metrics: {', '.join(bad[:4])}{f' and {len(bad) - 4} more' if len(bad) > 4 else ''}"


@dataclass
class Alarm:
    """The divergence rule over a run's metric lines, seed by seed. Fed the same lines in the same
    order it reaches the same verdict, so a resumed run rebuilds it from metrics.jsonl."""

    scale: float
    gaps: dict = field(default_factory=dict)  # seed -> recent ood_gap values
    fired: dict = field(default_factory=dict)  # seed -> {"step", "reason"}

    def observe(self, line: dict) -> dict | None:
        """Take one metric line; returns the alarm if this line fired it (once per seed)."""
        seed = line["seed"]
        if seed in self.fired:
            return None
        reason = non_finite(line) or (self._off_bound(line) if "q_above_bound" in line else None)
        if reason is None:
            return None
        self.fired[seed] = {"step": int(line["step"]), "reason": reason}
        return self.fired[seed]

    def _off_bound(self, line: dict) -> str | None:
        reason = None
        if line["q_above_bound"] > ALARM_BOUND_SHARE:
            reason = (f"{100 * line['q_above_bound']:.1f}% of probe Q-values above the value bound "
                      f"(largest {line['q_max']:.4g})")
        gaps = self.gaps.setdefault(line["seed"], [])
        gaps.append(line["ood_gap"])
        del gaps[:-GAP_WINDOW]
        if reason is None and len(gaps) == GAP_WINDOW:
            rises = sum(b > a for a, b in zip(gaps, gaps[1:], strict=False))
            grown = gaps[-1] - gaps[0]
            if rises >= GAP_WINDOW - 2 and grown > GAP_RISE * self.scale and gaps[-1] > GAP_RISE * self.scale:
                reason = (f"OOD gap grew from {gaps[0]:.4g} to {gaps[-1]:.4g} over the last "
                          f"{GAP_WINDOW} checks")
        return reason


def summary(monitor_info: dict, alarm: Alarm, seeds: list[int], stopped: dict | None = None) -> dict:
    """What diagnostics.json holds."""
    return {
        **monitor_info,
        "alarm": {str(s): alarm.fired.get(s) for s in seeds},
        "fired": sorted(alarm.fired),
        "stopped": stopped,
    }
