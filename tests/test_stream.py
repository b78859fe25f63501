"""Streamed datasets (tether.data.stream, tether.engine.window): a folder of Parquet files read a
row group at a time gives the same rows, counts and statistics as the same data in memory; the
window samples every row at the same rate; a streamed run resumes bit-identically; bad files are
one line naming the file and the row."""

from __future__ import annotations

import json

import jax
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import tether
from helpers import assert_one_line_error, run_cli
from tether.data.audit import audit
from tether.data.stream import open_stream, write_parts
from tether.data.summary import describe
from tether.engine.window import Feed
from tether.errors import DatasetError

GROUP = 200  # rows per row group in these files: several groups per file, episodes across them


def _part(seed: int, episodes: int = 20, discrete: bool = False) -> tether.Dataset:
    rng = np.random.default_rng(seed)
    lengths = rng.integers(30, 110, episodes)
    n = int(lengths.sum())
    obs = rng.normal(size=(n, 5)).astype(np.float32)
    ends = np.cumsum(lengths) - 1
    nxt = np.roll(obs, -1, axis=0)
    nxt[ends] = rng.normal(size=(episodes, 5))
    terminal, timeout = np.zeros(n, bool), np.zeros(n, bool)
    terminal[ends[::2]], timeout[ends[1::2]] = True, True
    timeout[ends[-1]] = False
    terminal[ends[-1]] = seed % 2 == 0  # odd parts end unfinished: the file's log was cut there
    if discrete:
        actions, space = rng.integers(0, 3, n), tether.Discrete(3)
    else:
        actions, space = rng.uniform(-1, 1, (n, 2)).astype(np.float32), tether.Box([-1, -1], [1, 1])
    return tether.Dataset.from_transitions(obs, actions, rng.normal(size=n), nxt, terminal, timeout, space,
                                           metadata={"gamma": 0.9})


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    parts = [_part(s) for s in range(3)]
    path = write_parts(parts, tmp_path_factory.mktemp("stream") / "log", row_group_rows=GROUP)
    return path, parts


def test_the_stream_counts_what_the_data_in_memory_counts(folder):
    path, parts = folder
    streamed = open_stream(path, window=400, block=100)
    # several row groups per file, each as write_parts was asked to cut them
    assert len(streamed.groups) > len(parts)
    assert all(pq.ParquetFile(f).metadata.row_group(0).num_rows == GROUP for f in streamed.files)
    whole = [describe(p) for p in parts]
    info = describe(streamed)
    assert info["steps"] == sum(w["steps"] for w in whole)
    assert info["episodes"] == sum(w["episodes"] for w in whole)
    assert info["terminals"] == sum(w["terminals"] for w in whole)
    assert info["timeouts"] == sum(w["timeouts"] for w in whole)
    assert info["unfinished_last_episode"] == whole[-1]["unfinished_last_episode"]
    returns = np.concatenate([p.episode_returns for p in parts])
    np.testing.assert_allclose(streamed.episode_returns, returns, rtol=1e-12)
    np.testing.assert_array_equal(streamed.episode_lengths, np.concatenate([p.episode_lengths for p in parts]))
    obs = np.concatenate([p.observations for p in parts]).astype(np.float64)
    np.testing.assert_allclose(streamed.stats.observations.mean, obs.mean(0), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(streamed.stats.observations.std, obs.std(0), rtol=1e-10)
    actions = np.concatenate([p.actions for p in parts]).astype(np.float64)
    np.testing.assert_allclose(info["action_stats"]["std"], actions.std(0), rtol=1e-10)
    report = audit(streamed, k=10)
    assert report["steps"] == info["steps"] and report["coverage_sample"]["steps"] <= 200_000
    # a second opening of the same files has the same digest; another file changes it
    assert open_stream(path).sha256 == streamed.sha256
    assert open_stream(path / "part-00000.parquet").sha256 != streamed.sha256


def test_a_pass_of_the_stream_holds_every_row_once_with_its_next_observation(folder):
    path, parts = folder
    streamed = open_stream(path, window=400, block=100)
    whole = [p.select_episodes(np.arange(p.num_episodes)) for p in parts]
    obs = np.concatenate([w.observations for w in whole])
    nxt = np.concatenate([w.next_observations for w in whole])
    actions = np.concatenate([w.actions for w in whole])
    rewards = np.concatenate([w.rewards for w in whole])
    terminal = np.concatenate([w.terminals for w in whole])
    last = np.concatenate([np.isin(np.arange(w.num_steps), w.episode_ends - 1) for w in whole])
    n = streamed.num_steps
    blocks = [streamed.block(j, seed=7) for j in range(-(-2 * n // 100))]
    got = {k: np.concatenate([b[k] for b in blocks]) for k in blocks[0]}
    first, second = got["rows"][:n], got["rows"][n:2 * n]
    assert sorted(first) == list(range(n)) and sorted(second) == list(range(n))
    assert not np.array_equal(first, second)  # each pass has its own order of row groups
    rows = got["rows"]
    np.testing.assert_array_equal(got["observations"], obs[rows])
    np.testing.assert_array_equal(got["next_observations"], nxt[rows])
    np.testing.assert_array_equal(got["actions"], actions[rows])
    np.testing.assert_array_equal(got["rewards"], rewards[rows])
    np.testing.assert_array_equal(got["terminals"], terminal[rows])
    np.testing.assert_array_equal(got["has_next_action"], ~last[rows])
    going = ~last[rows]
    np.testing.assert_array_equal(got["next_actions"][going], actions[rows[going] + 1])
    # the sample of whole episodes the monitors use is a valid Dataset of the log's own episodes
    sample = streamed.sample(max_steps=500)
    assert 0 < sample.num_steps <= 500 and sample.num_episodes >= 1


def test_the_window_samples_every_row_at_the_same_rate(tmp_path):
    """Exact rule: per period every resident row is drawn with probability 1/W per draw, and every
    block of the stream is resident for M periods, except the first M−1 blocks of a run (fewer). So
    after P passes a row's expected share is within (M−1)/(M·P) of uniform; the draws add their
    binomial noise (here about 0.5 % of 40 000 draws a row, four standard deviations 2 %). Stated
    tolerance: 5 %. The rule and these numbers hold at any size of log: five episodes (346 rows in
    eight pieces, two of them partial) take half the periods of ten."""
    path = write_parts([_part(5, episodes=3), _part(6, episodes=2)], tmp_path / "log", row_group_rows=GROUP)
    streamed = open_stream(path, window=200, block=50)  # M = 4 slots of 50 rows
    feed = Feed(streamed, seed=3)
    n, draws = streamed.num_steps, 50_000
    periods = 40 * n // 50  # 40 passes
    counts = np.zeros(n)
    key = jax.random.PRNGKey(0)
    window, rows = feed.window_at(0), feed.rows_at(0)
    # The window's own draws, its positions program compiled with XLA's optimisations (which
    # tests/conftest.py turns off): the same bits, three times as fast, and they are most of this
    # test's time.
    positions = jax.jit(lambda w, k: w.positions(k, draws)).lower(window, key).compile(
        compiler_options={"xla_backend_optimization_level": 2, "xla_llvm_disable_expensive_passes": False})
    for t in range(periods):
        key, sub = jax.random.split(key)
        drawn = np.asarray(positions(window, sub))
        if t == 0:
            np.testing.assert_array_equal(drawn, np.asarray(window.positions(sub, draws)))
        counts += np.bincount(rows[drawn], minlength=n)
        if t < 8:  # the device window holds the blocks the schedule names, in their slots
            np.testing.assert_array_equal(rows, feed.rows_at(t))
            np.testing.assert_array_equal(np.asarray(window.observations), np.concatenate(
                [streamed.block(b, 3)["observations"] for b in feed.blocks_at(t)]))
        window = feed.advance(window, t)
        slot = t % feed.slots
        rows[slot * 50:(slot + 1) * 50] = streamed.block(t + feed.slots, 3)["rows"]
    share = counts / counts.mean()
    assert np.abs(share - 1).max() < 0.05, np.abs(share - 1).max()
    assert counts.min() > 0


def test_a_streamed_run_resumes_bit_identically_and_refuses_another_window(folder, tmp_path):
    path, _ = folder
    streamed = open_stream(path, window=400, block=100)
    kw = dict(steps=400, chunk_size=100, checkpoint_every=100, progress=False, diagnostics=True)
    whole = tether.train(streamed, "td3bc", {"hidden": (32, 32)}, out=tmp_path / "whole", **kw)
    tether.train(streamed, "td3bc", {"hidden": (32, 32)}, out=tmp_path / "cut", **{**kw, "steps": 200})
    resumed = tether.train(open_stream(path, window=400, block=100), "td3bc", {"hidden": (32, 32)},
                           out=tmp_path / "cut", resume=True, **kw)
    for a, b in zip(jax.tree.leaves(whole.state), jax.tree.leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    record = json.loads((tmp_path / "whole" / "config.json").read_text())["dataset"]
    assert record["stream"] == {"files": 3, "row_groups": len(streamed.groups), "window": 400, "block": 100}
    assert record["sha256"] == streamed.sha256
    with pytest.raises(tether.ConfigError, match="another window"):
        tether.train(open_stream(path, window=800, block=100), "td3bc", {"hidden": (32, 32)},
                     out=tmp_path / "cut", resume=True, **kw)
    assert whole.metrics[-1]["step"] == 400 and np.isfinite(whole.metrics[-1]["loss"])
    # Cal-QL reads each row's return to its episode's end, which a window of the stream does not hold
    with pytest.raises(tether.ConfigError, match="calql reads each row's Monte-Carlo return.*is streamed"):
        tether.train(streamed, "calql", {"hidden": (32, 32)}, out=tmp_path / "calql", **kw)
    assert not (tmp_path / "calql").exists()


def test_the_commands_read_a_folder_as_a_stream(folder, tmp_path):
    path, _ = folder
    info = run_cli("dataset", "info", path, "--json")
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["stream"]["files"] == 3 and summary["steps"] == open_stream(path).num_steps
    valid = run_cli("dataset", "validate", path)
    assert valid.returncode == 0 and "valid" in valid.stdout
    report = run_cli("audit", path, "--json", "-")
    assert report.returncode == 0 and "coverage_sample" in json.loads(report.stdout)
    trained = run_cli("train", "--algo", "bc", "--dataset", path, "--steps", "200", "--chunk-size", "100",
                      "--batch-size", "32", "--window", "400", "--block", "100", "--out", tmp_path / "run",
                      "--no-diagnostics")
    assert trained.returncode == 0, trained.stderr
    again = run_cli("train", "--config", tmp_path / "run" / "config.json", "--out", tmp_path / "again")
    assert again.returncode == 0, again.stderr
    assert (json.loads((tmp_path / "again" / "config.json").read_text())["dataset"]["stream"]
            == json.loads((tmp_path / "run" / "config.json").read_text())["dataset"]["stream"])
    streamed_file = run_cli("dataset", "info", path / "part-00001.parquet", "--stream", "--json")
    assert json.loads(streamed_file.stdout)["stream"]["files"] == 1


def _write(path, ds, rows=GROUP):
    write_parts([ds], path, row_group_rows=rows)
    return path / "part-00000.parquet"


def _broken(tmp_path, column: str, row: int, value) -> None:
    """The part file with one value replaced, rewritten through pyarrow with its tether header."""
    file = _write(tmp_path / "log", _part(0))
    table = pq.read_table(file)
    values = table.column(column).to_pylist()
    values[row] = value
    table = table.set_column(table.schema.get_field_index(column), column,
                             pa.array(values, type=table.schema.field(column).type))
    pq.write_table(table, file, row_group_size=GROUP)


@pytest.mark.parametrize("column, row, value, words", [
    ("reward", 333, float("nan"), ["rewards has 1 rows with NaN values (first at row 333)", "part-00000.parquet"]),
    ("step", 450, 7, ["column step is 7 at row 450", "part-00000.parquet"]),
    ("observation", 205, None, ["column observation is null at row 205", "part-00000.parquet"]),
])
def test_a_bad_row_is_named_with_its_file(tmp_path, column, row, value, words):
    _broken(tmp_path, column, row, value)
    with pytest.raises(DatasetError) as e:
        open_stream(tmp_path / "log")
    for w in words:
        assert w in str(e.value), str(e.value)
    assert_one_line_error(run_cli("dataset", "validate", tmp_path / "log"), *words)


def test_files_that_do_not_belong_together_are_refused(tmp_path):
    write_parts([_part(0), _part(1, discrete=True)], tmp_path / "mixed", row_group_rows=GROUP)
    assert_one_line_error(run_cli("dataset", "info", tmp_path / "mixed"), "part-00001.parquet", "does not match")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "part-00000.parquet").write_bytes(b"not parquet at all")
    assert_one_line_error(run_cli("dataset", "validate", tmp_path / "junk"),
                          "part-00000.parquet is not a readable Parquet file")
    (tmp_path / "empty").mkdir()
    assert_one_line_error(run_cli("dataset", "info", tmp_path / "empty"), "empty is a folder")
    with pytest.raises(DatasetError, match="holds no .parquet files"):
        open_stream(tmp_path / "empty")
    bad = run_cli("train", "--algo", "bc", "--dataset", tmp_path / "mixed", "--steps", "10", "--window", "0",
                  "--out", tmp_path / "run")
    assert bad.returncode == 2 and "--window" in bad.stderr
    assert not (tmp_path / "run").exists()


def test_a_long_episode_is_cut_to_the_sample_size_and_a_flipped_byte_is_refused(tmp_path):
    one = _part(0, episodes=1)  # one episode of 30-110 steps, its file's only one
    long = tether.Dataset.concatenate([one] * 1).with_metadata(gamma=0.9)
    streamed = open_stream(write_parts([long], tmp_path / "long", row_group_rows=16))
    sample = streamed.sample(max_steps=20)
    assert sample.num_steps == 20 and sample.num_episodes == 1
    assert sample.timeouts[-1] and not sample.terminals[-1]  # cut by the sample, not ended
    np.testing.assert_array_equal(sample.observations, long.observations[:20])
    np.testing.assert_array_equal(sample.final_observations[0], long.observations[20])
    file = _write(tmp_path / "flip", _part(1))
    raw = bytearray(file.read_bytes())
    raw[len(raw) // 3] ^= 0xFF  # inside the data pages
    file.write_bytes(bytes(raw))
    assert_one_line_error(run_cli("dataset", "validate", tmp_path / "flip"), "part-00000.parquet")
