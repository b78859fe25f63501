"""The engine: reproducibility, resume, vmapped seeds, run folders and refusals."""

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

from tether.data import Box, Dataset, Discrete
from tether.engine import Run, train
from tether.errors import ConfigError, DatasetError


@pytest.fixture(scope="module")
def data() -> Dataset:
    rng = np.random.default_rng(0)
    n = 600
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    term = np.zeros(n, bool)
    term[49::50] = True
    return Dataset.from_transitions(obs, rng.integers(0, 3, n), rng.normal(size=n), np.roll(obs, -1, 0),
                                    term, np.zeros(n, bool), Discrete(3), origin="synthetic")


SMALL = {"hidden": (16, 16)}


def leaves(run):
    return jax.tree.leaves(run.state)


def same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b), strict=True))


def test_same_seed_gives_identical_parameters(data):
    a = train(data, "dqn", SMALL, steps=200, seeds=2, chunk_size=100, batch_size=32, progress=False)
    b = train(data, "dqn", SMALL, steps=200, seeds=2, chunk_size=100, batch_size=32, progress=False)
    c = train(data, "dqn", SMALL, steps=200, seeds=2, seed=5, chunk_size=100, batch_size=32, progress=False)
    assert same(a, b)
    assert not same(a, c)
    assert a.metrics == b.metrics


def test_resume_is_bit_identical_to_an_uninterrupted_run(data, tmp_path):
    kw = dict(steps=400, seeds=2, chunk_size=100, batch_size=32, checkpoint_every=100, progress=False)
    full = train(data, "dqn", SMALL, out=tmp_path / "full", **kw)
    train(data, "dqn", SMALL, out=tmp_path / "cut", **{**kw, "steps": 200})
    resumed = train(data, "dqn", SMALL, out=tmp_path / "cut", resume=True, **kw)
    assert resumed.step == 400
    assert same(full, resumed)
    lines = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert lines == (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    assert same(Run.load(tmp_path / "cut"), full)


def test_resume_after_a_crash_drops_metrics_past_the_checkpoint(data, tmp_path):
    kw = dict(seeds=1, chunk_size=100, batch_size=32, checkpoint_every=200, progress=False)
    full = train(data, "bc", SMALL, steps=400, out=tmp_path / "full", **kw)
    train(data, "bc", SMALL, steps=300, out=tmp_path / "cut", **kw)
    # a crash after step 300: the last checkpoint was step 300 (the end), pretend it was 200
    ckpts = sorted((tmp_path / "cut" / "checkpoints").glob("*.msgpack"))
    ckpts[-1].unlink()
    (tmp_path / "cut" / "params.msgpack").unlink()
    with open(tmp_path / "cut" / "metrics.jsonl", "a") as f:
        f.write('{"step": 3')  # a torn line
    resumed = train(data, "bc", SMALL, steps=400, out=tmp_path / "cut", resume=True, **kw)
    assert same(full, resumed)
    assert [m["step"] for m in resumed.metrics] == [100, 200, 300, 400]


def test_resume_from_a_step_between_chunks(data, tmp_path):
    kw = dict(seeds=1, chunk_size=100, batch_size=32, checkpoint_every=100, progress=False)
    full = train(data, "dqn", SMALL, steps=400, out=tmp_path / "full", **kw)
    train(data, "dqn", SMALL, steps=150, out=tmp_path / "cut", **kw)
    resumed = train(data, "dqn", SMALL, steps=400, out=tmp_path / "cut", resume=True, **kw)
    assert same(full, resumed)
    # chunks realign to multiples of chunk_size, and checkpoints keep coming
    assert [m["step"] for m in resumed.metrics] == [100, 150, 200, 300, 400]
    names = sorted(p.name for p in (tmp_path / "cut" / "checkpoints").glob("*.msgpack"))
    assert names == ["step_0000000300.msgpack", "step_0000000400.msgpack"]


def test_damaged_run_files_are_refused_by_name(data, tmp_path):
    kw = dict(seeds=1, chunk_size=10, batch_size=4, progress=False)
    train(data, "bc", SMALL, steps=10, out=tmp_path / "r", **kw)
    (tmp_path / "r" / "params.msgpack").write_bytes(b"not msgpack at all")
    shutil.rmtree(tmp_path / "r" / "checkpoints")  # nothing to fall back to (see test_run_folders.py)
    with pytest.raises(ConfigError, match="params.msgpack is damaged"):
        Run.load(tmp_path / "r")
    train(data, "bc", {"hidden": (8,)}, steps=10, out=tmp_path / "other", **kw)
    (tmp_path / "r" / "params.msgpack").write_bytes((tmp_path / "other" / "params.msgpack").read_bytes())
    with pytest.raises(ConfigError, match="belongs to another run"):
        Run.load(tmp_path / "r")
    (tmp_path / "r" / "config.json").write_text("{ torn")
    with pytest.raises(ConfigError, match="config.json is not a readable tether run config"):
        train(data, "bc", SMALL, steps=20, out=tmp_path / "r", resume=True, **kw)
    with pytest.raises(ConfigError, match="config.json is not a readable"):
        Run.load(tmp_path / "r")


def test_a_fresh_start_clears_stale_checkpoints(data, tmp_path):
    kw = dict(seeds=1, chunk_size=10, batch_size=4, checkpoint_every=10, progress=False)
    train(data, "bc", SMALL, steps=50, out=tmp_path / "r", **kw)
    (tmp_path / "r" / "config.json").unlink()
    train(data, "bc", SMALL, steps=20, out=tmp_path / "r", **kw)
    names = sorted(p.name for p in (tmp_path / "r" / "checkpoints").glob("*.msgpack"))
    assert names == ["step_0000000010.msgpack", "step_0000000020.msgpack"]


def test_sampled_batches_bootstrap_timeouts_and_not_terminals(tiny_discrete):
    from tether.engine import DeviceData

    batch = DeviceData.from_dataset(tiny_discrete).sample(jax.random.PRNGKey(0), 500)
    obs, nxt = np.asarray(batch.observations), np.asarray(batch.next_observations)
    rows = (obs[:, 0] / 2).astype(int)  # tiny_discrete's row r has observation [2r, 2r + 1]
    expected_next = {0: [2, 3], 1: [4, 5], 2: [100, 101], 3: [8, 9], 4: [102, 103], 5: [12, 13],
                     6: [104, 105]}
    assert set(rows.tolist()) == set(range(7))
    for r, n in zip(rows, nxt, strict=True):
        assert n.tolist() == expected_next[r]
    # only row 2 really ended; row 4's timeout bootstraps from its final observation
    assert np.array_equal(np.asarray(batch.terminals) == 1.0, rows == 2)
    assert np.array_equal(np.asarray(batch.rewards), tiny_discrete.rewards[rows])


def test_a_non_numeric_gamma_hint_is_refused(data):
    with pytest.raises(DatasetError, match="metadata gamma of synthetic must be a number"):
        train(data.with_metadata(gamma="0.9x"), "dqn", steps=1, progress=False)


def test_vmapped_seeds_equal_separate_runs(data):
    together = train(data, "dqn", SMALL, steps=200, seeds=3, chunk_size=100, batch_size=32, progress=False)
    for i in range(3):
        alone = train(data, "dqn", SMALL, steps=200, seeds=1, seed=i, chunk_size=100, batch_size=32,
                      progress=False)
        for x, y in zip(jax.tree.leaves(together.seed_state(i)), leaves(alone), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y)[0], rtol=1e-5, atol=1e-6)


def test_run_folder_layout(data, tmp_path):
    run = train(data, "dqn", SMALL, steps=300, seeds=2, chunk_size=100, batch_size=32,
                checkpoint_every=100, out=tmp_path / "r", progress=False)
    folder = tmp_path / "r"
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["algo"] == "dqn" and cfg["algo_config"]["hidden"] == [16, 16]
    assert cfg["settings"]["steps"] == 300 and cfg["dataset"]["steps"] == data.num_steps
    lines = [json.loads(x) for x in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [(m["step"], m["seed"]) for m in lines] == [(s, k) for s in (100, 200, 300) for k in (0, 1)]
    assert {"q_data", "q_ood", "td_error", "loss"} <= set(lines[0])
    assert len(list((folder / "checkpoints").glob("step_*.msgpack"))) == 2  # the last two kept
    assert (folder / "params.msgpack").is_file()
    assert not list(folder.rglob(".*tmp*"))
    loaded = Run.load(folder)
    assert loaded.step == 300 and same(loaded, run)
    obs = data.observations[:7]
    assert np.array_equal(loaded.act(obs), run.act(obs))


def test_dataset_gamma_hint_is_used_unless_overridden(data):
    hinted = data.with_metadata(gamma=0.5)
    assert train(hinted, "dqn", SMALL, steps=1, chunk_size=1, batch_size=4, progress=False).config.gamma == 0.5
    run = train(hinted, "dqn", {**SMALL, "gamma": 0.7}, steps=1, chunk_size=1, batch_size=4, progress=False)
    assert run.config.gamma == 0.7


def test_refusals(data, tmp_path):
    with pytest.raises(ConfigError, match="unknown algorithm .cql2.*known: bc, bcq, cql, dqn, iql"):
        train(data, "cql2", steps=1)
    with pytest.raises(ConfigError, match="dqn has no option lr"):
        train(data, "dqn", {"lr": 1.0}, steps=1)
    with pytest.raises(ConfigError, match="steps must be an integer >= 1, got 0"):
        train(data, "dqn", steps=0)
    cont = Dataset.from_transitions(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros(3), np.zeros((3, 2)),
                                    [0, 0, 1], [0, 0, 0], Box((-1.0,), (1.0,)), origin="cont.npz")
    with pytest.raises(ConfigError, match="dqn takes discrete actions but dataset cont.npz has continuous"):
        train(cont, "dqn", steps=1)
    train(data, "bc", SMALL, steps=10, chunk_size=10, batch_size=4, out=tmp_path / "r", progress=False)
    with pytest.raises(ConfigError, match="already holds a run"):
        train(data, "bc", SMALL, steps=10, chunk_size=10, batch_size=4, out=tmp_path / "r", progress=False)
    with pytest.raises(ConfigError, match="algo_config differs"):
        train(data, "bc", {"hidden": (8,)}, steps=20, chunk_size=10, batch_size=4, out=tmp_path / "r",
              resume=True, progress=False)
    with pytest.raises(ConfigError, match="not a run folder"):
        Run.load(tmp_path)


def test_on_the_cpu_the_dataset_is_held_once_and_its_device_copy_reused(tiny_continuous, tmp_path):
    """The device's buffers are host memory on the CPU backend: the Parquet reader's arrays are
    aligned so that the device takes them as its buffers with no copy (observations and final
    observations as the two halves of one array), the Dataset's large arrays are then read-only
    views of them, as is any reference a caller kept, a second run reuses them, and replacing an
    array of the Dataset builds them anew."""
    from tether.data import host
    from tether.data.dataset import load_file
    from tether.engine.device import DeviceData, _with_finals

    ds = load_file(tiny_continuous.save(tmp_path / "d.parquet"))
    kept = {name: getattr(ds, name) for name in ("observations", "final_observations", "actions", "rewards")}
    assert all(host.aligned(a) for name, a in kept.items() if name != "final_observations")
    joint = _with_finals(ds)
    assert joint.ctypes.data == ds.observations.ctypes.data and len(joint) == ds.num_steps + ds.num_episodes
    first = train(ds, "bc", {"hidden": (8,)}, steps=4, chunk_size=2, batch_size=4, progress=False)
    data = DeviceData.from_dataset(ds)
    device = {"observations": data.observations, "actions": data.actions, "rewards": data.rewards}
    for name, buffer in device.items():
        assert np.asarray(buffer).ctypes.data == kept[name].ctypes.data, f"{name} was copied"
        assert not getattr(ds, name).flags.writeable and not kept[name].flags.writeable, name
    assert np.shares_memory(ds.final_observations, np.asarray(data.observations))
    np.testing.assert_array_equal(ds.observations, tiny_continuous.observations)  # the same values
    again = train(ds, "bc", {"hidden": (8,)}, steps=4, chunk_size=2, batch_size=4, progress=False)
    assert DeviceData.from_dataset(ds) is data
    for a, b in zip(jax.tree.leaves(first.state), jax.tree.leaves(again.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ds.rewards = ds.rewards * 2.0
    assert DeviceData.from_dataset(ds) is not data


def test_a_dataset_built_in_memory_is_copied_to_the_device_and_the_callers_arrays_stay_writable(tiny_continuous):
    """An array the device could not take as it is (not aligned as tether.data.host makes them)
    is copied, and the caller's own array is left as it was."""
    from tether.data import host
    from tether.engine.device import DeviceData

    src = tiny_continuous.observations
    obs = host.empty(src.nbytes + 16, np.uint8)[16:].view(src.dtype).reshape(src.shape)  # 16 bytes off
    obs[...] = src
    ds = dataclasses.replace(tiny_continuous, observations=obs)

    data = DeviceData.from_dataset(ds)
    assert not np.shares_memory(obs, np.asarray(data.observations)) and obs.flags.writeable
    np.testing.assert_array_equal(np.asarray(data.observations)[:len(obs)], obs)


def test_a_box_built_from_lists_is_hashable_and_equal_to_its_tuple_twin():
    box = Box([-1, 0], np.array([1.0, 2.0]))
    assert box == Box((-1.0, 0.0), (1.0, 2.0)) and hash(box) == hash(Box((-1.0, 0.0), (1.0, 2.0)))
    assert box.low == (-1.0, 0.0) and all(isinstance(x, float) for x in box.high)


def test_keep_programs_false_drops_the_initialiser_and_the_search_once_used(tiny_continuous):
    """`tether train` (one run per process) drops the compiled programs only a run's start uses;
    by default they are kept for the next run in the process."""
    from tether import algos
    from tether.algos.core import Spec
    from tether.data import audit
    from tether.engine import device

    algorithm, cfg, _ = algos.configure("bc", {"hidden": (8,)}, "continuous")
    spec = Spec(tiny_continuous.obs_dim, tiny_continuous.action_space)
    initializer = device._initializer(algorithm, spec, cfg)
    kept = train(tiny_continuous, "bc", {"hidden": (8,)}, steps=2, chunk_size=2, batch_size=4, progress=False)
    assert initializer._cache_size() == 1 and audit._merge_jit._cache_size() >= 1
    dropped = train(tiny_continuous, "bc", {"hidden": (8,)}, steps=2, chunk_size=2, batch_size=4, progress=False,
                    keep_programs=False)
    assert initializer._cache_size() == 0 and audit._merge_jit._cache_size() == 0
    for a, b in zip(jax.tree.leaves(kept.state), jax.tree.leaves(dropped.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
