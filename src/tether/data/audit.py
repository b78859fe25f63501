"""Coverage of a dataset before any training: what the data can support, and where a learned policy
would be extrapolating. `tether audit` prints it; the training monitors reuse `nearest` and
`neighbour_action_shares` for their policy-to-data distance. `check_behavior_probs` tests logged
behaviour probabilities against the action counts on tabular data (import, validate and OPE)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field as _field

import numpy as np

from tether.data.dataset import Dataset, metadata_gamma
from tether.data.summary import Stats, describe, stats_of
from tether.errors import DatasetError

NEIGHBOURS = 50  # k of the k-nearest-neighbour coverage: enough to estimate a share of 2%
AUDIT_STATES = 2_000  # states at which state-conditional coverage is measured
NEIGHBOUR_POOL = 200_000  # at most this many logged steps are searched for neighbours
RARE_SHARE = 0.05  # an action below this share of a state's neighbours is "rarely taken there"
RARE_ACTION = 0.01  # an action below this share of all steps gets a warning of its own
_BLOCK = 1_024  # dataset rows per distance block: bounds memory at a few P × _BLOCK floats
# (the divergence monitor's start set a training run's peak: the 1 024 probe states' search of
# 200 000 rows peaked 450 MB above the process at 16 384 rows, 100 MB at 4 096 and 60 MB at
# 1 024, in about the same time)


def standardize(obs: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Observations scaled per dimension by the reference's mean and std (constant dims kept at 0).
    The statistics are taken in blocks of rows (two passes, float64), and the rows are scaled
    in blocks too, so a reference of every logged step costs no copy of it and the float64
    intermediates stay at one block: pass only the rows to scale as `obs`."""
    n, block = len(reference), 1 << 16
    mean = sum(reference[i:i + block].sum(axis=0, dtype=np.float64) for i in range(0, n, block)) / n
    var = sum(np.square(reference[i:i + block] - mean).sum(axis=0) for i in range(0, n, block)) / n
    std = np.sqrt(var)
    std = np.where(std > 0, std, 1.0)
    out = np.empty(obs.shape, np.float32)
    for i in range(0, len(obs), block):
        out[i:i + block] = (obs[i:i + block] - mean) / std
    return out


def neighbours(ds: Dataset, rows: np.ndarray, k: int) -> np.ndarray:
    """[len(rows), k] the logged steps nearest each queried step, among reference_rows, in
    observations standardized by every logged step's statistics (the step itself counts)."""
    ref = reference_rows(ds.num_steps)
    scaled = standardize(ds.observations[np.concatenate([rows, ref])], ds.observations)
    return ref[nearest(scaled[:len(rows)], scaled[len(rows):], k)]


def nearest(queries: np.ndarray, points: np.ndarray, k: int) -> np.ndarray:
    """Indices [Q, k] of each query's k nearest points (Euclidean), nearest first, by blocks of
    points so memory stays at Q × _BLOCK distances; the top-k runs compiled."""
    import jax.numpy as jnp

    k = min(k, len(points))
    q = jnp.asarray(queries, jnp.float32)
    best_d = jnp.full((len(q), k), jnp.inf, jnp.float32)
    best_i = jnp.zeros((len(q), k), jnp.int32)
    pts = np.asarray(points, np.float32)
    for start in range(0, len(pts), _BLOCK):
        block = pts[start:start + _BLOCK]
        valid = len(block)
        if valid < _BLOCK and len(pts) > _BLOCK:  # pad the last block: one compiled shape
            block = np.concatenate([block, np.zeros((_BLOCK - valid, pts.shape[1]), np.float32)])
        best_d, best_i = _merge_block(q, jnp.asarray(block), best_d, best_i, start, valid, k)
    return np.asarray(best_i, dtype=np.int64)


def _merge_block_impl(q, block, best_d, best_i, start, valid, k):
    import jax
    import jax.numpy as jnp

    d = (q * q).sum(1, keepdims=True) - 2.0 * q @ block.T + (block * block).sum(1)[None, :]
    d = jnp.where(jnp.arange(block.shape[0])[None, :] < valid, d, jnp.inf)
    neg, pos = jax.lax.top_k(-jnp.concatenate([best_d, d], axis=1), k)
    # positions below k are the best so far, the others rows of this block (no [Q, B] index array)
    kept = jnp.take_along_axis(best_i, jnp.minimum(pos, k - 1), axis=1)
    return -neg, jnp.where(pos < k, kept, start + pos - k).astype(jnp.int32)


def _merge_block(q, block, best_d, best_i, start, valid, k):
    global _merge_jit
    if _merge_jit is None:
        import jax

        _merge_jit = jax.jit(_merge_block_impl, static_argnums=6)
    return _merge_jit(q, block, best_d, best_i, start, valid, k)


_merge_jit = None


def release_search() -> None:
    """Drop the neighbour search's compiled program from memory (the next search compiles or
    loads it again): a process that searches once need not hold it while it trains."""
    if _merge_jit is not None:
        _merge_jit.clear_cache()


def neighbour_action_shares(ds: Dataset, rows: np.ndarray, k: int = NEIGHBOURS) -> np.ndarray:
    """[len(rows), n]: per queried step, the share of each action among its k nearest logged steps
    (standardized observations; the step itself counts as one of them). Discrete only."""
    idx = neighbours(ds, rows, k)
    n = ds.action_space.n
    counts = np.zeros((len(rows), n))
    np.add.at(counts, (np.repeat(np.arange(len(rows)), idx.shape[1]), ds.actions[idx].ravel()), 1.0)
    return counts / idx.shape[1]


def reference_rows(num_steps: int, size: int = NEIGHBOUR_POOL) -> np.ndarray:
    """The logged steps neighbours are searched among: all of them up to NEIGHBOUR_POOL, else an
    evenly spread subset of that size (the search costs queries × pool)."""
    if num_steps <= size:
        return np.arange(num_steps)
    return np.unique(np.linspace(0, num_steps - 1, size).round().astype(np.int64))


def audit_rows(num_steps: int, size: int = AUDIT_STATES) -> np.ndarray:
    """A fixed, evenly spread set of step indices: the same dataset always gets the same rows."""
    return np.unique(np.linspace(0, num_steps - 1, min(size, num_steps)).round().astype(np.int64))


def audit(ds, k: int = NEIGHBOURS) -> dict:
    """Everything `tether audit` reports, in plain Python types; `warnings` in plain words. A
    streamed dataset (tether.data.stream) is counted whole, and its coverage near similar states is
    measured on its sample of whole episodes (StreamedDataset.sample)."""
    stats = stats_of(ds)
    info = describe(ds, stats)
    gamma = dataset_gamma(ds)
    r_min, r_max = info["reward"]["min"], info["reward"]["max"]
    lengths, returns = stats.episode_lengths, stats.episode_returns
    low, high = value_range(r_min, r_max, gamma, horizon=int(lengths.max()))
    out = {
        "steps": info["steps"],
        "episodes": info["episodes"],
        "obs_dim": info["obs_dim"],
        "action_space": info["action_space"],
        "return": {**info["return"], **{f"p{q}": float(np.percentile(returns, q)) for q in (10, 50, 90)}},
        "episode_length": {**info["episode_length"],
                           "p50": float(np.percentile(lengths, 50))},
        "reward": {**info["reward"], "mean": float(stats.rewards.mean),
                   "distinct": int(min(len(stats.distinct), Stats.MAX_DISTINCT))},
        "gamma": gamma,
        "value_bound": [low, high],
        "terminals": info["terminals"],
        "timeouts": info["timeouts"],
        "unfinished_last_episode": info["unfinished_last_episode"],
        "behavior_probs": info["behavior_probs"],
        "warnings": [],
    }
    near = ds.sample() if getattr(ds, "streamed", False) else ds  # the steps coverage is measured among
    out["neighbours"] = min(k, near.num_steps)
    if near is not ds:
        out["coverage_sample"] = {"steps": near.num_steps, "episodes": near.num_episodes}
    rows = audit_rows(near.num_steps)
    out["coverage_states"] = int(len(rows))
    warn = out["warnings"]
    if ds.discrete:
        _discrete_coverage(near, stats, rows, k, out, warn)
    else:
        _continuous_coverage(near, info, rows, k, out, warn)
    if info["terminals"] == 0 and info["timeouts"] > 0:
        warn.append("no step is terminal: every episode was cut by a time limit, so values "
                    "bootstrap everywhere and only the discount keeps them bounded")
    if info["episodes"] < 10:
        warn.append(f"only {info['episodes']} episodes: returns and coverage estimates are rough")
    if r_min == r_max:
        warn.append(f"every reward is {r_min:g}: rewards alone cannot tell good actions from bad ones; "
                    "only terminations can")
    return out


def _discrete_coverage(ds: Dataset, stats: Stats, rows: np.ndarray, k: int, out: dict,
                       warn: list[str]) -> None:
    n = ds.action_space.n
    counts = stats.action_counts
    freq = counts / stats.steps
    out["action_counts"] = counts.tolist()
    out["action_freq"] = freq.tolist()
    out["action_entropy"] = _entropy(freq)
    shares = neighbour_action_shares(ds, rows, k)
    # behaviour entropy estimated per state from its neighbours' actions (a k-NN policy estimate)
    out["behavior_entropy"] = float(np.mean([_entropy(s) for s in shares]))
    out["behavior_entropy_max"] = float(np.log(n))
    if stats.behavior_rows:
        # logged probabilities give an unbiased estimate of the entropy: E[−log π(a|s)]
        out["behavior_entropy_logged"] = stats.behavior_neglog / stats.behavior_rows
    rare = shares < RARE_SHARE
    out["rare_share"] = RARE_SHARE
    out["rare_at_states"] = rare.mean(axis=0).tolist()  # per action: share of states where it is rare
    out["supported_actions_per_state"] = float((~rare).sum(axis=1).mean())
    out["single_action_states"] = float(((~rare).sum(axis=1) == 1).mean())
    out["rare_actions"] = [a for a in range(n) if freq[a] < RARE_ACTION]  # under RARE_ACTION of all steps
    for a in range(n):
        if freq[a] < RARE_ACTION:
            warn.append(f"action {a} appears in {100 * freq[a]:.2g}% of steps (under {100 * RARE_ACTION:g}%): "
                        f"a policy that chooses it is extrapolating")
        elif out["rare_at_states"][a] > 0.5:
            warn.append(f"action {a} is rare (under {100 * RARE_SHARE:g}% of the {k} nearest logged "
                        f"steps) at {100 * out['rare_at_states'][a]:.0f}% of states: choosing it there "
                        f"is extrapolating")
    if out["single_action_states"] > 0.5:
        warn.append(f"at {100 * out['single_action_states']:.0f}% of states the data shows essentially one "
                    f"action: the behaviour is near-deterministic, so the value of any other action "
                    f"there is a guess")


def _continuous_coverage(ds: Dataset, info: dict, rows: np.ndarray, k: int, out: dict,
                         warn: list[str]) -> None:
    space = ds.action_space
    width = np.asarray(space.high, dtype=np.float64) - np.asarray(space.low, dtype=np.float64)
    out["action_stats"] = stats = info["action_stats"]
    idx = neighbours(ds, rows, k)
    local_std = ds.actions[idx].astype(np.float64).std(axis=1)  # [rows, dims]: the neighbours' spread
    out["local_action_std"] = local_std.mean(axis=0).tolist()
    out["local_action_std_of_range"] = (local_std.mean(axis=0) / width).tolist()
    # differential entropy of a diagonal Gaussian fitted to each state's neighbours' actions
    var = np.maximum(local_std ** 2, 1e-12)
    out["behavior_entropy"] = float(np.mean(0.5 * np.log(2 * np.pi * np.e * var).sum(axis=1)))
    used = (np.asarray(stats["max"]) - np.asarray(stats["min"])) / width
    out["range_used"] = used.tolist()
    for d in range(space.dim):
        if out["local_action_std_of_range"][d] < 0.02:
            warn.append(f"action dimension {d}: at similar states the logged actions spread over under "
                        f"2% of its range: actions away from them are extrapolation")
        if used[d] < 0.5:
            warn.append(f"action dimension {d} uses {100 * used[d]:.0f}% of its declared range")


def _entropy(p: np.ndarray) -> float:
    p = np.asarray(p, dtype=np.float64)
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


def dataset_gamma(ds: Dataset, default: float = 0.99) -> float:
    """The discount the dataset's metadata declares, else the default where it declares none (a
    bad one is a DatasetError: tether.data.dataset.metadata_gamma)."""
    g = metadata_gamma(ds.metadata, ds.origin)
    return default if g is None else g


def value_range(r_min: float, r_max: float, gamma: float, horizon: int | None = None) -> tuple[float, float]:
    """The values a discounted return can take with rewards in [r_min, r_max] and episodes of any
    length ≥ 1 (a terminal may end them early): r_min/(1−γ) ≤ Q ≤ r_max/(1−γ) where the sign makes
    the long episode the extreme, else one step's reward. Undiscounted (γ = 1) needs a horizon."""
    if gamma < 1.0:
        longest = 1.0 / (1.0 - gamma)
    elif horizon is not None:
        longest = float(horizon)
    else:
        return -float("inf"), float("inf")
    low = r_min * longest if r_min < 0 else r_min
    high = r_max * longest if r_max > 0 else r_max
    return float(low), float(high)


def render(report: dict, title: str):
    """The audit as a rich table, with the warnings underneath."""
    from rich import box
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    t = Table(title=Text(title), show_header=False, box=box.SIMPLE, title_justify="left")
    t.add_column(style="bold")
    t.add_column()
    r, ln, rw = report["return"], report["episode_length"], report["reward"]
    t.add_row("steps / episodes", f"{report['steps']:,} / {report['episodes']:,}")
    t.add_row("return", f"mean {r['mean']:.4g} ± {r['std']:.4g}; p10 {r['p10']:.4g}, median "
                        f"{r['p50']:.4g}, p90 {r['p90']:.4g}; range [{r['min']:.4g}, {r['max']:.4g}]")
    t.add_row("episode length", f"mean {ln['mean']:.4g}, median {ln['p50']:.4g}, range [{ln['min']}, {ln['max']}]")
    t.add_row("reward", f"mean {rw['mean']:.4g}, range [{rw['min']:.4g}, {rw['max']:.4g}], "
                        f"{rw['distinct']:,} distinct values")
    lo, hi = report["value_bound"]
    t.add_row("value bound", f"[{lo:.4g}, {hi:.4g}] (γ = {report['gamma']:g})")
    t.add_row("ends", f"{report['terminals']:,} terminal, {report['timeouts']:,} timeout")
    k = report["neighbours"]
    if report["action_space"]["kind"] == "discrete":
        lines = []
        for a, (c, f) in enumerate(zip(report["action_counts"], report["action_freq"], strict=True)):
            rare = report["rare_at_states"][a]
            lines.append(f"{a:>3}  {c:>10,}  {100 * f:5.1f}%  rare at {100 * rare:3.0f}% of states")
        t.add_row("actions", "\n".join(lines))
        ent = f"{report['behavior_entropy']:.3g} nats (k-NN estimate; max {report['behavior_entropy_max']:.3g})"
        if "behavior_entropy_logged" in report:
            ent += f", {report['behavior_entropy_logged']:.3g} from logged probabilities"
        t.add_row("behaviour entropy", ent)
        t.add_row("coverage", f"{report['supported_actions_per_state']:.2f} actions per state taken in at "
                              f"least {100 * report['rare_share']:g}% of its {k} nearest steps "
                              f"({report['coverage_states']:,} states)")
    else:
        stats = report["action_stats"]
        lines = [f"{d:>3}  mean {stats['mean'][d]:.3g} ± {stats['std'][d]:.3g}, local ± "
                 f"{report['local_action_std'][d]:.3g} ({100 * report['local_action_std_of_range'][d]:.1f}% "
                 f"of range), range used {100 * report['range_used'][d]:.0f}%"
                 for d in range(len(stats["mean"]))]
        t.add_row("actions", "\n".join(lines))
        t.add_row("behaviour entropy", f"{report['behavior_entropy']:.3g} nats (Gaussian fit to the {k} "
                                       f"nearest steps' actions)")
    warnings = [Text("warning: " + w, style="yellow") for w in report["warnings"]] or [Text("no warnings")]
    return Group(t, *warnings)


# ---------------------------------------------------------------------- logged behaviour probabilities

MAX_TABULAR_STATES = 1000  # as tether.ope.behavior.tabular_states (which the data layer cannot import)
PROB_TOL = 0.05  # slack on a state's sum of probabilities and on a counts-vs-logged difference
PROB_STEADY = 1e-3  # one (observation, action) whose logged probabilities vary more is non-stationary
PROB_Z = 5.0  # binomial standard errors (arcsine scale) between the counts and the logged probability
PROB_MIN_VISITS = 30  # a state visited less often is not compared with its counts


@dataclass
class BehaviorProbCheck:
    """What check_behavior_probs found: errors (impossible probabilities) and warnings (a clear
    disagreement with the counts), one line each; checked is False, with the reason in about,
    where the rule does not apply."""

    checked: bool
    about: str
    states: int = 0
    errors: list[str] = _field(default_factory=list)
    warnings: list[str] = _field(default_factory=list)

    @property
    def error(self) -> str | None:
        return "; ".join(self.errors) or None


def tabular_rows(ds: Dataset, max_states: int = MAX_TABULAR_STATES) -> np.ndarray | None:
    """[N] the distinct-observation index of each step when the observations take at most
    max_states values and repeat (fewer than half as many values as steps), counting the live next
    observations as tether.ope.behavior.tabular_states does; else None."""
    nxt = np.concatenate([ds.observations, ds.final_observations])[ds.next_index]
    live = ~ds.terminals  # a terminal step's next observation is a placeholder, not a state
    obs = np.concatenate([ds.observations, nxt[live]])
    if len(np.unique(obs[: 4 * max_states], axis=0)) > max_states:  # cheap on continuous data
        return None
    inverse = _distinct_rows(obs)
    count = int(inverse.max()) + 1
    if count > max_states or count > 0.5 * ds.num_steps:
        return None
    return inverse[: ds.num_steps]


def _distinct_rows(obs: np.ndarray) -> np.ndarray:
    """np.unique(obs, axis=0)'s inverse, ~20x faster (0.3 s for 6.3 s on 367k ICU-Sepsis rows of
    47 values): rows keyed by a fixed random projection
    (column by column, so equal rows get equal keys bit for bit), the keys checked against the
    rows; a collision falls back to the row-wise unique."""
    w = np.random.default_rng(0).normal(size=obs.shape[1])
    key = np.zeros(len(obs))
    for j in range(obs.shape[1]):
        key += obs[:, j] * w[j]
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    reps = obs[first]
    if not all(np.array_equal(reps[inverse[i:i + _BLOCK]], obs[i:i + _BLOCK])
               for i in range(0, len(obs), _BLOCK)):
        inverse = np.unique(obs, axis=0, return_inverse=True)[1]
    return inverse.reshape(-1).astype(np.int64)


def check_behavior_probs(ds: Dataset, *, field: str = "behavior_probs",
                         row_name: Callable[[int], str] | None = None, states: np.ndarray | None = None,
                         tol: float = PROB_TOL) -> BehaviorProbCheck:
    """Logged behaviour probabilities against what a behaviour policy can log, on tabular data
    (discrete actions, observations that repeat: tabular_rows; `states` gives that grouping when
    the caller has it). Per distinct observation s and logged action a, with n(s) visits, n(s, a)
    of them taking a, and p the logged probabilities of those n(s, a) rows:

    Errors, where every logged action at s has one probability (max − min ≤ PROB_STEADY), so that
    probability is π_b(a|s) itself: the logged actions' probabilities sum to more than 1 + tol, or
    every action of the space was logged at s and they sum to less than 1 − tol. No statistics:
    this fires at any number of visits. Where a probability varies (the behaviour changed over the
    log, or depended on something the observation does not show), the taken actions' mean
    probabilities may rightly sum above 1 (the taken action tends to be the one that was likely
    then), so no sum rule applies there and only the warning below does.

    Warning, at states with n(s) ≥ PROB_MIN_VISITS: the counts' estimate c = n(s, a)/n(s) and the
    logged probability h = the harmonic mean of p (π_b(a|s) itself for a stationary behaviour, and
    for a changing one still the average probability over the visits, which c estimates too) differ
    by more than PROB_Z binomial standard errors on the arcsine scale,
    2·√n(s)·|asin √c − asin √h| > PROB_Z (the binomial's standard error there is 1/(2√n) at any
    probability; the plain ±5·√(h(1−h)/n) interval is far too narrow at small h), and by more than
    tol, so that the mismatch moves more than tol of the state's visits.

    tol = 0.05: float32 rounding moves a sum by ~1e-7 and is no reason; probabilities stored
    rounded to 2 decimals keep a sum of up to 10 of them within 0.05 (to 3 decimals, of 50), while
    the broken logs this is for are far off (probabilities halved: sums of 0.5).

    Lines name the field, the dataset's origin, how many states are off, and the first of them (by
    row): its observation, visits, the numbers and its first row (row_name(r) words a row, default
    "row r")."""
    name = row_name or (lambda r: f"row {r}")
    if ds.behavior_probs is None:
        return BehaviorProbCheck(False, f"{ds.origin} has no behavior_probs")
    if not ds.discrete:
        return BehaviorProbCheck(False, "continuous actions: behavior_probs are densities")
    p = ds.behavior_probs.astype(np.float64)
    if not np.all((p > 0) & (p <= 1)):  # NaN too: Dataset.validate names the row
        return BehaviorProbCheck(False, "behavior_probs are not all in (0, 1]")
    s = tabular_rows(ds) if states is None else np.asarray(states, np.int64)
    if s is None:
        return BehaviorProbCheck(False, f"{ds.origin} is not tabular (more than "
                                        f"{MAX_TABULAR_STATES} distinct observations, or few repeats)")
    k = ds.action_space.n
    cell = s * k + ds.actions
    order = np.argsort(cell, kind="stable")
    sc = cell[order]
    starts = np.flatnonzero(np.r_[True, sc[1:] != sc[:-1]])
    cells, n_sa = sc[starts], np.diff(np.r_[starts, len(sc)])
    c_state, c_action = cells // k, cells % k
    first = order[starts]  # stable sort: each (s, a)'s first row
    ps = p[order]
    mean = np.add.reduceat(ps, starts) / n_sa
    harmonic = n_sa / np.add.reduceat(1.0 / ps, starts)
    spread = np.maximum.reduceat(ps, starts) - np.minimum.reduceat(ps, starts)
    # the same per state (cells are sorted by state)
    s_starts = np.flatnonzero(np.r_[True, c_state[1:] != c_state[:-1]])
    state = c_state[s_starts]
    total = np.add.reduceat(mean, s_starts)
    logged = np.diff(np.r_[s_starts, len(cells)])
    steady = np.maximum.reduceat(spread, s_starts) <= PROB_STEADY
    s_first = np.minimum.reduceat(first, s_starts)
    visits = np.bincount(s, minlength=int(s.max()) + 1)

    def where(i: int) -> str:
        return f"{_show_obs(ds, int(s_first[i]))} ({int(visits[state[i]])} visits, first at " \
               f"{name(int(s_first[i]))})"

    def probs(i: int) -> str:
        j = slice(s_starts[i], s_starts[i] + logged[i])
        return ", ".join(f"{act(a)}: {m:.4g}" for a, m in zip(c_action[j], mean[j], strict=True))

    labels = ds.metadata.get("action_labels")
    labels = labels if isinstance(labels, list) and len(labels) == k else None

    def act(a) -> str:  # an imported action by its label
        return str(int(a)) if labels is None else f"{int(a)} ({labels[int(a)]})"

    out = BehaviorProbCheck(True, f"{len(state)} observations", len(state))
    over = np.flatnonzero(steady & (total > 1 + tol))
    under = np.flatnonzero(steady & (logged == k) & (total < 1 - tol))
    for bad, rule in ((over, f"more than 1 + {tol:g}"), (under, f"less than 1 − {tol:g} where all "
                                                                f"{k} actions were logged")):
        if len(bad):
            i = int(bad[np.argmin(s_first[bad])])
            out.errors.append(
                f"{field} sum to {total[i]:.4g} ({rule}) at {len(bad)} of {len(state)} observations "
                f"in {ds.origin}: at observation {where(i)} the logged actions' probabilities are "
                f"{probs(i)}; a behaviour policy's probabilities at a state sum to 1")
    n_s = visits[c_state]
    c = n_sa / n_s
    z = 2.0 * np.sqrt(n_s) * np.abs(np.arcsin(np.sqrt(c)) - np.arcsin(np.sqrt(harmonic)))
    off = np.flatnonzero((n_s >= PROB_MIN_VISITS) & (z > PROB_Z) & (np.abs(c - harmonic) > tol))
    if len(off):
        j = int(off[np.argmin(first[off])])
        i = int(np.searchsorted(state, c_state[j]))
        off_states = np.unique(c_state[off])
        share = visits[off_states].sum() / ds.num_steps
        out.warnings.append(
            f"{field} disagree with the action counts at {len(off_states)} of {len(state)} "
            f"observations ({100 * share:.0f}% of steps) in {ds.origin}: at observation {where(i)} "
            f"action {act(c_action[j])} is logged with "
            f"{'probability' if spread[j] <= PROB_STEADY else 'probabilities of harmonic mean'} "
            f"{harmonic[j]:.4g} but was taken "
            f"at {int(n_sa[j])} of {int(n_s[j])} visits ({c[j]:.4g}; {z[j]:.0f} binomial standard "
            f"errors apart, more than {PROB_Z:g}); the probabilities are wrong, or the behaviour "
            "depended on something the observations do not show")
    return out


def require_behavior_probs(ds: Dataset, **kwargs) -> list[str]:
    """check_behavior_probs's warnings; its errors as one DatasetError."""
    check = check_behavior_probs(ds, **kwargs)
    if check.errors:
        raise DatasetError(check.error)
    return check.warnings


def _show_obs(ds: Dataset, row: int, most: int = 8) -> str:
    """A step's observation for a message: by the imported columns where the metadata names them
    (a one-hot category as its column=value), else its first `most` values."""
    obs = ds.observations[row]
    names = ds.metadata.get("observation_columns")
    if isinstance(names, list) and len(names) == len(obs):
        one_hot = {f"{c}={v}" for c, values in (ds.metadata.get("categories") or {}).items()
                   for v in values}
        parts = [n if n in one_hot else f"{n}={float(v):g}" for n, v in zip(names, obs, strict=True)
                 if n not in one_hot or v == 1]
    else:
        parts = [f"{float(v):g}" for v in obs]
    more = f", … ({len(parts)} values)" if len(parts) > most else ""
    return f"[{', '.join(parts[:most])}{more}]"
