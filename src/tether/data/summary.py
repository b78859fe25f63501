"""A dataset at a glance: the numbers `tether dataset info` prints, as plain JSON-ready values."""

from __future__ import annotations

import json

import numpy as np
from rich import box
from rich.table import Table
from rich.text import Text

from tether.data.dataset import Dataset

MAX_ACTIONS_SHOWN = 20  # beyond this the histogram stops being readable in a terminal


def describe(ds: Dataset) -> dict:
    """Counts and statistics of a (valid, non-empty) dataset, in plain Python types."""
    returns = ds.episode_returns
    lengths = ds.episode_lengths
    info = {
        "steps": ds.num_steps,
        "episodes": ds.num_episodes,
        "obs_dim": ds.obs_dim,
        "action_space": ds.action_space.to_dict(),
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
        "reward": {"min": float(ds.rewards.min()), "max": float(ds.rewards.max())},
        "terminals": int(ds.terminals.sum()),
        "timeouts": int(ds.timeouts.sum()),
        "unfinished_last_episode": not bool(ds.terminals[-1] or ds.timeouts[-1]),
        "behavior_probs": ds.behavior_probs is not None,
    }
    if ds.discrete:
        counts = np.bincount(ds.actions, minlength=ds.action_space.n)
        info["action_counts"] = counts.tolist()
        info["action_freq"] = (counts / ds.num_steps).tolist()
    else:
        a = ds.actions.astype(np.float64)
        info["action_stats"] = {
            "min": a.min(axis=0).tolist(),
            "max": a.max(axis=0).tolist(),
            "mean": a.mean(axis=0).tolist(),
            "std": a.std(axis=0).tolist(),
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
