"""Minari datasets: one recorded by Minari's own DataCollector, read by tether; tether datasets
written as Minari datasets, read back by tether and by Minari itself."""

from dataclasses import replace

import gymnasium as gym
import minari
import numpy as np
import pytest
from minari import DataCollector

from helpers import assert_one_line_error, run_cli
from tether.data import Discrete, load_file
from tether.data.formats.minari import read_minari, write_minari
from tether.errors import DatasetError

ARRAYS = ("observations", "actions", "rewards", "terminals", "timeouts", "episode_starts",
          "final_observations", "behavior_probs")


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture
def collected(minari_root):
    """CartPole with a 15-step limit under Minari's DataCollector, and what the loop saw."""
    env = DataCollector(gym.make("CartPole-v1", max_episode_steps=15))
    env.action_space.seed(0)
    seen = []
    for ep in range(12):
        obs, _ = env.reset(seed=ep)
        steps = {"obs": [obs], "act": [], "rew": [], "term": [], "trunc": []}
        while True:
            a = env.action_space.sample()
            obs, r, term, trunc, _ = env.step(a)
            for k, v in zip(("act", "rew", "term", "trunc"), (a, r, term, trunc), strict=True):
                steps[k].append(v)
            steps["obs"].append(obs)
            if term or trunc:
                break
        seen.append(steps)
    env.create_dataset(dataset_id="cartpole/random-v0", eval_env="CartPole-v1",
                       algorithm_name="random", author="tests",
                       author_email="tests@example.org", code_permalink="tests/data/test_minari.py",
                       description="CartPole, uniform actions, 15-step limit")
    env.close()
    return seen


def test_datacollector_dataset_read_by_id_and_by_folder(collected, minari_root):
    ds = read_minari("cartpole/random-v0")
    assert ds.num_episodes == 12
    assert ds.episode_lengths.tolist() == [len(s["act"]) for s in collected]
    assert np.array_equal(ds.observations, np.concatenate([np.array(s["obs"][:-1]) for s in collected]))
    assert np.array_equal(ds.final_observations, np.array([s["obs"][-1] for s in collected]))
    assert ds.terminals.tolist() == [bool(t) for s in collected for t in s["term"]]
    assert ds.timeouts.tolist() == [bool(t) for s in collected for t in s["trunc"]]
    assert 0 < ds.terminals.sum() < 12 and ds.terminals.sum() + ds.timeouts.sum() == 12
    assert ds.actions.tolist() == [int(a) for s in collected for a in s["act"]]
    assert ds.rewards.tolist() == [float(r) for s in collected for r in s["rew"]]
    assert ds.action_space == Discrete(2)
    assert ds.metadata["env_id"] == "CartPole-v1"
    assert ds.metadata["minari"]["dataset_id"] == "cartpole/random-v0"
    # and the same from the folder, both the dataset's and its data/ folder
    for folder in (minari_root / "cartpole" / "random-v0", minari_root / "cartpole" / "random-v0" / "data"):
        again = read_minari(folder)
        assert np.array_equal(again.observations, ds.observations)
        assert np.array_equal(again.timeouts, ds.timeouts)


def test_import_minari_cli(collected, minari_root, tmp_path):
    out = tmp_path / "cartpole.parquet"
    proc = run_cli("dataset", "import-minari", "cartpole/random-v0", "--out", out,
                   env={"MINARI_DATASETS_PATH": minari_root})
    assert proc.returncode == 0, proc.stderr
    assert "12 episodes" in proc.stdout
    ds = load_file(out)
    assert ds.timeouts.tolist() == [bool(t) for s in collected for t in s["trunc"]]
    proc = run_cli("dataset", "import-minari", "cartpole/nothing-v0", "--out", out,
                   env={"MINARI_DATASETS_PATH": minari_root})
    assert_one_line_error(proc, "no Minari dataset 'cartpole/nothing-v0' in")


@pytest.mark.parametrize("which", ["tiny_discrete", "tiny_continuous", "no_probs"])
def test_write_then_read_is_exact_and_minari_reads_it(which, request, tmp_path, minari_root):
    ds = request.getfixturevalue("tiny_discrete" if which == "no_probs" else which)
    if which == "no_probs":
        ds = replace(ds, behavior_probs=None)
    dest = write_minari(ds, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary folder left
    back = read_minari(dest)
    for name in ARRAYS:
        a, b = getattr(ds, name), getattr(back, name)
        assert (a is None and b is None) or (a.dtype == b.dtype and np.array_equal(a, b)), name
    assert back.action_space == ds.action_space and back.metadata == ds.metadata
    # Minari's own reader sees the same episodes
    md = minari.MinariDataset(dest / "data")
    assert md.total_episodes == ds.num_episodes and md.total_steps == ds.num_steps
    for k, ep in enumerate(md.iterate_episodes()):
        s, e = ds.episode_starts[k], ds.episode_ends[k]
        assert np.array_equal(ep.observations[:-1], ds.observations[s:e])
        assert np.array_equal(ep.observations[-1], ds.final_observations[k])
        assert ep.terminations.tolist() == ds.terminals[s:e].tolist()
        assert ep.truncations.tolist() == ds.timeouts[s:e].tolist()


def test_export_by_id_then_minari_load_dataset(tiny_discrete, tmp_path, minari_root):
    src = tiny_discrete.save(tmp_path / "tiny.parquet")
    proc = run_cli("dataset", "export-minari", src, "--id", "tether/tiny-v0",
                   env={"MINARI_DATASETS_PATH": minari_root})
    assert proc.returncode == 0, proc.stderr
    # a relative --out, from another folder
    proc2 = run_cli("dataset", "export-minari", src, "--out", "rel", cwd=tmp_path)
    assert proc2.returncode == 0, proc2.stderr
    assert read_minari(tmp_path / "rel").num_steps == 7
    md = minari.load_dataset("tether/tiny-v0")
    assert md.total_steps == 7 and md.action_space == gym.spaces.Discrete(3)
    assert "tether/tiny-v0" in minari.list_local_datasets()
    with pytest.raises(DatasetError, match="already exists; Minari datasets are never overwritten"):
        write_minari(tiny_discrete, dataset_id="tether/tiny-v0")
    with pytest.raises(DatasetError, match="is not a Minari dataset id"):
        write_minari(tiny_discrete, dataset_id="no version")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="is a folder but not a Minari dataset"):
        read_minari(tmp_path / "empty")


def test_a_failed_write_leaves_nothing(tiny_discrete, tmp_path):
    with pytest.raises(DatasetError, match="cannot be stored as JSON"):
        write_minari(tiny_discrete.with_metadata(when=object()), tmp_path / "out")
    assert list(tmp_path.iterdir()) == []
