"""D4RL HDF5 files: episodes cut at terminals and timeouts, the transitions D4RL's own
qlearning_dataset makes, next_observations, infos/* and the refusals of bad files."""


import h5py
import numpy as np
import pytest

from helpers import run_cli
from tether.data import Box, DatasetError, Discrete, load_file
from tether.data.formats import save

# 12 rows: episode A rows 0-3 ends terminal, B rows 4-8 ends by timeout, C rows 9-11 is cut by
# the end of the file; then a single-row timeout episode D (row 12) in the variant below.
N = 12
TERMINALS = np.zeros(N, bool)
TERMINALS[3] = True
TIMEOUTS = np.zeros(N, bool)
TIMEOUTS[8] = True


def observations(n=N):
    return (np.arange(n * 3, dtype=np.float32).reshape(n, 3) / 4).astype(np.float32)


def write_d4rl(path, n=N, terminals=TERMINALS, timeouts=TIMEOUTS, next_obs=False, infos=True,
               actions=None, drop=()):
    rng = np.random.default_rng(0)
    obs = observations(n)
    arrays = {
        "observations": obs,
        "actions": rng.uniform(-1, 1, size=(n, 2)).astype(np.float32) if actions is None else actions,
        "rewards": np.arange(n, dtype=np.float32) - 5,
        "terminals": terminals,
        "timeouts": timeouts,
    }
    if next_obs:
        nxt = np.concatenate([obs[1:], obs[-1:] + 100])
        ends = np.flatnonzero(terminals | timeouts)
        nxt[ends] = obs[ends] + 100  # the successor that the next row does not hold
        arrays["next_observations"] = nxt
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            if k not in drop:
                f.create_dataset(k, data=v)
        if infos:
            f.create_dataset("infos/qpos", data=rng.normal(size=(n, 4)))
            f.create_dataset("infos/action_log_probs", data=np.full(n, -0.5))
            f.create_dataset("metadata/algorithm", data="SAC")
    return path


def qlearning_dataset(path):
    """D4RL's own qlearning_dataset(terminate_on_end=False) loop, as the reference."""
    with h5py.File(path, "r") as f:
        d = {k: f[k][()] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    out = {k: [] for k in ("obs", "act", "rew", "next", "done")}
    for i in range(len(d["rewards"]) - 1):
        if d["timeouts"][i]:
            continue  # D4RL skips the step whose successor it does not have
        out["obs"].append(d["observations"][i])
        out["next"].append(d["observations"][i + 1])
        out["act"].append(d["actions"][i])
        out["rew"].append(d["rewards"][i])
        out["done"].append(bool(d["terminals"][i]))
    return {k: np.array(v) for k, v in out.items()}


def test_without_next_observations_matches_d4rls_transitions(tmp_path):
    path = write_d4rl(tmp_path / "hopper.hdf5")
    ds = load_file(path)
    obs = observations()
    # A: rows 0-3 (terminal); B: rows 4-7 with a timeout on 7 bootstrapping from row 8's
    # observation; C: rows 9-10, unfinished, its final observation row 11
    assert ds.episode_starts.tolist() == [0, 4, 8]
    assert ds.num_steps == 10
    assert np.flatnonzero(ds.terminals).tolist() == [3]
    assert np.flatnonzero(ds.timeouts).tolist() == [7]
    assert ds.final_observations[1].tolist() == obs[8].tolist()
    assert ds.final_observations[2].tolist() == obs[11].tolist()
    ref = qlearning_dataset(path)
    assert np.array_equal(ds.observations, ref["obs"])
    assert np.array_equal(ds.actions, ref["act"])
    assert np.array_equal(ds.rewards, ref["rew"])
    assert np.array_equal(ds.terminals, ref["done"])
    live = ~ds.terminals  # D4RL's next observation of a terminal step is the next episode's start
    assert np.array_equal(ds.next_observations[live], ref["next"][live])
    assert ds.action_space == Box((-1.0, -1.0), (1.0, 1.0))
    assert ds.behavior_probs.tolist() == pytest.approx([np.exp(-0.5)] * 10)
    assert ds.metadata["d4rl"] == {"algorithm": "SAC"}
    assert ds.metadata["d4rl_infos"] == {"action_log_probs": [], "qpos": [4]}


def test_with_next_observations_every_row_is_a_step(tmp_path):
    path = write_d4rl(tmp_path / "walker.h5", next_obs=True, infos=False)
    ds = load_file(path)
    obs = observations()
    assert ds.num_steps == N and ds.episode_starts.tolist() == [0, 4, 9]
    assert np.flatnonzero(ds.terminals).tolist() == [3]
    assert np.flatnonzero(ds.timeouts).tolist() == [8]
    # the timeout step's successor comes from next_observations, not from row 9
    assert ds.final_observations[1].tolist() == (obs[8] + 100).tolist()
    with h5py.File(path, "r") as f:
        assert np.array_equal(ds.next_observations, f["next_observations"][()])
    assert ds.behavior_probs is None and ds.metadata["next_observations"] is True


def test_single_row_timeout_episode_and_discrete_actions(tmp_path):
    n = 6
    term = np.array([0, 0, 1, 0, 0, 0], bool)
    tout = np.array([0, 0, 0, 1, 0, 1], bool)  # row 3 is a one-row episode cut by its limit
    path = write_d4rl(tmp_path / "d.hdf5", n=n, terminals=term, timeouts=tout, infos=False,
                      actions=np.array([0, 1, 2, 1, 0, 1]))
    ds = load_file(path)
    assert ds.action_space == Discrete(3)
    assert ds.episode_starts.tolist() == [0, 3]  # rows 0-2, then row 4 (row 3 had no step)
    assert ds.actions.tolist() == [0, 1, 2, 0]
    assert ds.timeouts.tolist() == [False, False, False, True]
    assert ds.final_observations[1].tolist() == observations(n)[5].tolist()
    assert any("single timeout row" in note for note in ds.metadata["notes"])


def test_convert_and_info_through_the_cli(tmp_path):
    src = write_d4rl(tmp_path / "hopper.hdf5")
    out = tmp_path / "hopper.parquet"
    proc = run_cli("dataset", "convert", src, out)
    assert proc.returncode == 0, proc.stderr
    assert np.array_equal(load_file(out).observations, load_file(src).observations)
    with pytest.raises(DatasetError, match=r"reads \.hdf5 files \(D4RL HDF5\) but does not write"):
        save(load_file(out), tmp_path / "back.hdf5")


def test_bad_files_are_refused_by_name(tmp_path):
    with pytest.raises(DatasetError, match=r"^m\.hdf5 has no array 'rewards' \(D4RL keys"):
        load_file(write_d4rl(tmp_path / "m.hdf5", drop=("rewards",)))
    p = tmp_path / "short.hdf5"
    with h5py.File(p, "w") as f:
        f["observations"] = observations()
        f["actions"] = np.zeros((N - 1, 2), np.float32)
        f["rewards"] = np.zeros(N)
        f["terminals"] = TERMINALS
    with pytest.raises(DatasetError, match=r"^actions has 11 rows but observations has 12 in short\.hdf5"):
        load_file(p)
    whole = write_d4rl(tmp_path / "whole.hdf5").read_bytes()
    (tmp_path / "cut.hdf5").write_bytes(whole[: len(whole) // 3])
    with pytest.raises(DatasetError, match=r"^cut\.hdf5 is not a readable HDF5 file"):
        load_file(tmp_path / "cut.hdf5")
    minari_like = tmp_path / "main_data.hdf5"
    with h5py.File(minari_like, "w") as f:
        f["episode_0/observations"] = observations()
    with pytest.raises(DatasetError, match="it is a Minari data file"):
        load_file(minari_like)
