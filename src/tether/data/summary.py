"""A dataset at a glance: the numbers `tether dataset info` prints, as plain JSON-ready values."""

from __future__ import annotations

import json

import numpy as np
from rich import box
from rich.table import Table
from rich.text import Text

from tether.data.dataset import Dataset

MAX_ACTIONS_SHOWN = 20  # beyond this the histogram stops being readable in a terminal


def mean_interval(values) -> tuple[float, float, float]:
    """The mean of `values` and its normal 95 % interval (NaN ends for fewer than two values):
    how the online stages state a realised return."""
    values = np.asarray(values, np.float64)
    m = float(values.mean())
    half = 1.96 * float(values.std(ddof=1)) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
    return m, m - half, m + half


class Moments:
    """Count, mean, spread, min and max of each column of rows added block by block, in float64
    (blocks merged as Chan, Golub and LeVeque's pairwise update): one block gives NumPy's own
    mean and std."""

    def __init__(self, dim: int | None):
        shape = () if dim is None else (dim,)
        self.n, self.mean, self.m2 = 0, np.zeros(shape), np.zeros(shape)
        self.min, self.max = np.full(shape, np.inf), np.full(shape, -np.inf)

    def add(self, x: np.ndarray) -> None:
        if not len(x):
            return
        x = x.astype(np.float64)
        nb, mb = len(x), x.mean(axis=0)
        m2b = np.square(x - mb).sum(axis=0)
        delta, total = mb - self.mean, self.n + nb
        self.mean = self.mean + delta * (nb / total)
        self.m2 = self.m2 + m2b + np.square(delta) * (self.n * nb / total)
        self.n = total
        self.min, self.max = np.minimum(self.min, x.min(axis=0)), np.maximum(self.max, x.max(axis=0))

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.n, 1))


class Stats:
    """What `describe` and `audit` report of a dataset, gathered from its rows block by block: a
    Dataset in memory is one block (Stats.of), a streamed one (tether.data.stream) as many as it
    has row groups, in bounded memory. Episodes are numbered across blocks; an episode a block
    cuts continues in the next."""

    MAX_DISTINCT = 1_000_000  # distinct rewards are counted up to this many

    def __init__(self, action_space, obs_dim: int, observations: bool = False):
        self.action_space, self.obs_dim = action_space, obs_dim
        self.discrete = action_space.kind == "discrete"
        self.steps = self.terminals = self.timeouts = 0
        self.last_ended = False
        self.rewards = Moments(None)
        self.distinct = np.zeros(0, np.float32)
        self.action_counts = np.zeros(action_space.n, np.int64) if self.discrete else None
        self.actions = None if self.discrete else Moments(action_space.dim)
        self.observations = Moments(obs_dim) if observations else None  # what normalisation needs
        self.behavior_rows, self.behavior_neglog = 0, 0.0
        self._lengths: list[np.ndarray] = []
        self._returns: list[np.ndarray] = []
        self._open: tuple[int, int, float] | None = None  # (episode, length, return) a block cut

    @classmethod
    def of(cls, ds: Dataset) -> Stats:
        stats = cls(ds.action_space, ds.obs_dim)
        stats.add(ds.episode_index, ds.actions, ds.rewards, ds.terminals, ds.timeouts, ds.behavior_probs)
        return stats.close()

    def add(self, episode, actions, rewards, terminals, timeouts, behavior_probs=None,
            observations=None) -> None:
        """Rows in log order; `episode` their episode numbers, non-decreasing, the first one the
        episode the previous block ended in or the next."""
        n = len(rewards)
        if not n:
            return
        self.steps += n
        self.terminals += int(terminals.sum())
        self.timeouts += int(timeouts.sum())
        self.last_ended = bool(terminals[-1] or timeouts[-1])
        self.rewards.add(rewards)
        if len(self.distinct) <= self.MAX_DISTINCT:
            self.distinct = np.union1d(self.distinct, np.unique(rewards))
        if self.discrete:
            self.action_counts += np.bincount(actions, minlength=self.action_space.n)
        else:
            self.actions.add(actions)
        if self.observations is not None:
            self.observations.add(observations)
        if behavior_probs is not None:
            self.behavior_rows += n
            self.behavior_neglog += float(-np.log(behavior_probs.astype(np.float64)).sum())
        starts = np.concatenate([[0], np.flatnonzero(np.diff(episode)) + 1])
        lengths = np.diff(np.append(starts, n))
        returns = np.add.reduceat(rewards.astype(np.float64), starts)
        if self._open is not None:
            ep, length, ret = self._open
            if int(episode[0]) == ep:  # the episode the last block cut goes on here
                lengths[0] += length
                returns[0] += ret
            else:
                self._lengths.append(np.array([length]))
                self._returns.append(np.array([ret]))
        self._lengths.append(lengths[:-1])
        self._returns.append(returns[:-1])
        self._open = (int(episode[-1]), int(lengths[-1]), float(returns[-1]))

    def close(self) -> Stats:
        if self._open is not None:
            _, length, ret = self._open
            self._lengths.append(np.array([length]))
            self._returns.append(np.array([ret]))
            self._open = None
        self.episode_lengths = np.concatenate(self._lengths).astype(np.int64)
        self.episode_returns = np.concatenate(self._returns)
        return self


def stats_of(ds) -> Stats:
    """A Dataset's Stats, or a streamed dataset's, gathered when it was opened."""
    return ds.stats if getattr(ds, "streamed", False) else Stats.of(ds)


def describe(ds, stats: Stats | None = None) -> dict:
    """Counts and statistics of a (valid, non-empty) dataset, in plain Python types: a Dataset, or
    a streamed dataset; `stats`: its Stats where the caller has them."""
    stats = stats or stats_of(ds)
    returns, lengths = stats.episode_returns, stats.episode_lengths
    info = {
        "steps": stats.steps,
        "episodes": int(len(lengths)),
        "obs_dim": stats.obs_dim,
        "action_space": stats.action_space.to_dict(),
        "return": {
            "mean": float(returns.mean()),
            "std": float(returns.std()),
            "min": float(returns.min()),
            "max": float(returns.max()),
        },
        "episode_length": {
            "mean": float(lengths.mean()),
            "min": int(lengths.min()),
            "max": int(lengths.max()),
        },
        "reward": {"min": float(stats.rewards.min), "max": float(stats.rewards.max)},
        "terminals": stats.terminals,
        "timeouts": stats.timeouts,
        "unfinished_last_episode": not stats.last_ended,
        "behavior_probs": stats.behavior_rows > 0,
    }
    if stats.discrete:
        counts = stats.action_counts
        info["action_counts"] = counts.tolist()
        info["action_freq"] = (counts / stats.steps).tolist()
    else:
        a = stats.actions
        info["action_stats"] = {
            "min": a.min.tolist(),
            "max": a.max.tolist(),
            "mean": a.mean.tolist(),
            "std": a.std.tolist(),
        }
    info["metadata"] = dict(ds.metadata)
    return info


def _g(x: float) -> str:
    return f"{x:.4g}"


def render(info: dict, title: str) -> Table:
    """A two-column table of describe()'s output, with the action histogram in counts and %."""
    # Text, not str: file names and metadata may hold "[...]", which rich would read as markup.
    table = Table(title=Text(title), show_header=False, box=box.SIMPLE, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    space = info["action_space"]
    ret, length, rew = info["return"], info["episode_length"], info["reward"]

    table.add_row("steps", f"{info['steps']:,}")
    last = " (last one unfinished)" if info["unfinished_last_episode"] else ""
    table.add_row("episodes", f"{info['episodes']:,}{last}")
    table.add_row(
        "episode length", f"mean {_g(length['mean'])}, min {length['min']}, max {length['max']}"
    )
    table.add_row(
        "return",
        f"mean {_g(ret['mean'])} ± {_g(ret['std'])}, min {_g(ret['min'])}, max {_g(ret['max'])}",
    )
    table.add_row("reward", f"min {_g(rew['min'])}, max {_g(rew['max'])}")
    table.add_row("ends", f"{info['terminals']:,} terminal, {info['timeouts']:,} timeout")
    table.add_row("observation dim", str(info["obs_dim"]))
    table.add_row("behavior probs", "yes" if info["behavior_probs"] else "no")

    if space["kind"] == "discrete":
        table.add_row("action space", f"discrete, {space['n']} actions")
        counts, freq = info["action_counts"], info["action_freq"]
        width = len(f"{max(counts):,}")
        # an imported event log keeps its action labels: show them next to the integers
        labels = [str(v) for v in info["metadata"].get("action_labels", [])]
        labels += [""] * (len(counts) - len(labels))
        lw = max(map(len, labels), default=0)
        lines = [
            f"{a:>3}{'  ' + label.ljust(lw) if lw else ''}  {c:>{width},}  {100 * f:5.1f}%  {'█' * round(20 * f)}"
            for a, (c, f, label) in enumerate(zip(counts, freq, labels, strict=True))
        ][:MAX_ACTIONS_SHOWN]
        if len(counts) > MAX_ACTIONS_SHOWN:
            lines.append(f"… {len(counts) - MAX_ACTIONS_SHOWN} more actions")
        table.add_row("actions", "\n".join(lines))
    else:
        low, high = space["low"], space["high"]
        table.add_row("action space", f"continuous, {len(low)} dims")
        stats = info["action_stats"]
        lines = [
            f"{d:>3}  mean {_g(stats['mean'][d])} ± {_g(stats['std'][d])}, "
            f"range [{_g(stats['min'][d])}, {_g(stats['max'][d])}] of [{_g(low[d])}, {_g(high[d])}]"
            for d in range(len(low))
        ]
        table.add_row("actions", "\n".join(lines))

    for key, value in info["metadata"].items():
        if key == "categories" and isinstance(value, dict):  # one-hot columns of an event log
            shown = "\n".join(f"{c}: {', '.join(map(str, v))}" for c, v in value.items())
        elif key == "import" and isinstance(value, dict):
            shown = "\n".join([f"from {value.get('from')}", *value.get("notes", [])])
        elif key in ("observation_columns", "action_labels") and isinstance(value, list):
            shown = ", ".join(map(str, value))
        else:
            shown = value if isinstance(value, str) else json.dumps(value, default=str)
        table.add_row(Text(f"meta: {key}"), Text(shown))
    return table
