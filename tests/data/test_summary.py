"""describe() gives exact counts and statistics; render() shows them as a readable table."""

import json
import math
from dataclasses import replace

from rich.console import Console

from tether.data.summary import describe, render


def _text(info: dict, title: str = "tiny.parquet") -> str:
    console = Console(width=120, record=True, color_system=None)
    console.print(render(info, title))
    return console.export_text()


def test_describe_discrete(tiny_discrete):
    info = describe(tiny_discrete)
    assert json.loads(json.dumps(info)) == info
    mean = (3.0 - 0.5 + 3.0) / 3
    std = math.sqrt(((3.0 - mean) ** 2 * 2 + (-0.5 - mean) ** 2) / 3)
    assert math.isclose(info["return"].pop("std"), std, rel_tol=1e-12)
    assert info == {
        "steps": 7,
        "episodes": 3,
        "obs_dim": 2,
        "action_space": {"kind": "discrete", "n": 3},
        "return": {"mean": mean, "min": -0.5, "max": 3.0},
        "episode_length": {"mean": 7 / 3, "min": 2, "max": 3},
        "reward": {"min": -1.0, "max": 3.0},
        "terminals": 1,
        "timeouts": 1,
        "unfinished_last_episode": True,
        "behavior_probs": True,
        "action_counts": [2, 4, 1],
        "action_freq": [2 / 7, 4 / 7, 1 / 7],
        "metadata": {"source": "synthetic", "gamma": 0.99, "nested": {"a": [1, 2.5, {"b": None}]}},
    }


def test_describe_continuous(tiny_continuous):
    info = describe(tiny_continuous)
    assert info["steps"] == 5 and info["episodes"] == 2 and info["obs_dim"] == 3
    assert info["unfinished_last_episode"] is False
    assert info["behavior_probs"] is False
    assert info["terminals"] == 1 and info["timeouts"] == 1
    assert info["return"]["min"] == 0.75 and info["return"]["max"] == 2.0
    assert info["episode_length"] == {"mean": 2.5, "min": 2, "max": 3}
    assert "action_counts" not in info
    stats = info["action_stats"]
    assert stats["min"] == [-1.0, -1.0]
    assert stats["max"] == [1.0, 2.0]
    assert stats["mean"] == [0.0, 0.5]
    assert math.isclose(stats["std"][0], math.sqrt(0.5), rel_tol=1e-12)
    assert stats["std"][1] == 1.0
    assert json.loads(json.dumps(info)) == info


def test_describe_finished_last_episode(tiny_discrete):
    tiny_discrete.terminals[6] = True
    info = describe(tiny_discrete)
    assert info["unfinished_last_episode"] is False
    assert info["terminals"] == 2


def test_describe_counts_unused_actions_as_zero(tiny_discrete):
    tiny_discrete.action_space = replace(tiny_discrete.action_space, n=5)
    assert describe(tiny_discrete)["action_counts"] == [2, 4, 1, 0, 0]


def test_render_discrete_shows_histogram_in_counts_and_percent(tiny_discrete):
    text = _text(describe(tiny_discrete))
    assert "tiny.parquet" in text
    assert "3 (last one unfinished)" in text
    assert "1 terminal, 1 timeout" in text
    lines = [line.split() for line in text.splitlines()]
    assert ["0", "2", "28.6%", "██████"] in [line[-4:] for line in lines]
    assert ["1", "4", "57.1%", "███████████"] in [line[-4:] for line in lines]
    assert ["2", "1", "14.3%", "███"] in [line[-4:] for line in lines]
    assert '{"a": [1, 2.5, {"b": null}]}' in text


def test_render_continuous_and_markup_in_names(tiny_continuous):
    ds = tiny_continuous.with_metadata(description="[bold]not markup[/bold]")
    text = _text(describe(ds), title="runs[1].npz")
    assert "runs[1].npz" in text
    assert "[bold]not markup[/bold]" in text
    assert "continuous, 2 dims" in text
    assert "mean 0.5 ± 1, range [-1, 2] of [-1, 2]" in text


def test_render_caps_a_long_action_list(tiny_discrete):
    info = {**describe(tiny_discrete), "action_counts": [1] * 30, "action_freq": [1 / 30] * 30}
    text = _text(info)
    assert "… 10 more actions" in text
    assert sum("3.3%" in line for line in text.splitlines()) == 20
