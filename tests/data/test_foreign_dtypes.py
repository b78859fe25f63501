"""Files of other people's making with the wrong dtypes: strings where numbers belong and flags
that are not 0 or 1 are one DatasetError naming the file, the field (and the first bad row),
checked before any conversion; never a traceback, never a 0.5 read as True."""

import h5py
import numpy as np
import pytest

from helpers import assert_one_line_error, run_cli
from tether.data import Dataset, DatasetError, Discrete, load_file
from tether.data.formats.minari import read_minari, write_minari

N = 8


def write_hdf5(path, **changes):
    """A D4RL file of one terminal episode (rows 0-3) and one cut by a timeout (rows 4-7)."""
    terminals, timeouts = np.zeros(N, bool), np.zeros(N, bool)
    terminals[3], timeouts[7] = True, True
    arrays = {"observations": np.arange(N * 2, dtype=np.float32).reshape(N, 2),
              "actions": np.linspace(-1, 1, N, dtype=np.float32).reshape(N, 1),
              "rewards": np.ones(N, np.float32), "terminals": terminals, "timeouts": timeouts,
              **changes}
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
    return path


@pytest.mark.parametrize(("field", "values", "message"), [
    ("observations", np.array([[b"1.5", b"2"]] * N), r"observations holds byte strings \(dtype \|S3\), not numbers"),
    ("actions", np.array([b"left"] * N), r"actions holds byte strings \(dtype \|S4\), not numbers"),
    ("rewards", np.array(["1.0"] * N, dtype=h5py.string_dtype()), r"rewards holds Python objects"),
    ("terminals", np.array([0, 0, 0, 0.5, 0, 0, 0, 0]), r"terminals is 0\.5 at row 3 \(1 rows are neither 0 nor 1\)"),
    ("timeouts", np.array([0, 0, 0, 0, 0, 0, 0, 2]), r"timeouts is 2 at row 7 "),
    ("terminals", np.array([0, 0, np.nan, 1, 0, 0, 0, 0]), r"terminals is nan at row 2 "),
    ("observations", np.float32(3.0), r"observations is a single value, not one row per step"),
    ("terminals", np.zeros((N, 2)), r"terminals has shape \(8, 2\), expected one value per row"),
])
def test_hdf5_fields_of_the_wrong_kind_are_refused_by_name(tmp_path, field, values, message):
    path = write_hdf5(tmp_path / "bad.hdf5", **{field: values})
    with pytest.raises(DatasetError, match=message) as e:
        load_file(path)
    assert str(e.value).endswith("in bad.hdf5")
    assert_one_line_error(run_cli("dataset", "validate", path), field, "bad.hdf5")


def test_hdf5_flags_stored_as_0_and_1_numbers_are_read(tmp_path):
    terminals, timeouts = np.zeros(N), np.zeros(N, np.int8)
    terminals[3], timeouts[7] = 1.0, 1
    ds = load_file(write_hdf5(tmp_path / "numbers.hdf5", terminals=terminals, timeouts=timeouts))
    assert ds.episode_starts.tolist() == [0, 4]
    assert np.flatnonzero(ds.terminals).tolist() == [3]


def test_npz_fields_of_the_wrong_kind_are_refused_by_name(tmp_path, tiny_discrete):
    good = dict(np.load(tiny_discrete.save(tmp_path / "good.npz")))
    cases = [
        ("observations", good["observations"].astype(str), r"observations holds strings \(dtype <U"),
        ("actions", np.array(["up"] * 7), r"actions holds strings"),
        ("terminals", np.array([0, 0, 0.5, 0, 0, 0, 0]), r"terminals is 0\.5 at row 2 "),
        ("timeouts", np.array([0, 0, 0, 0, 3, 0, 0]), r"timeouts is 3 at row 4 "),
        ("rewards", np.float32(1.0), r"rewards is a single value, not one row per step"),
    ]
    for field, values, message in cases:
        path = tmp_path / f"bad-{field}.npz"
        np.savez(path, **{**good, field: values})
        with pytest.raises(DatasetError, match=f"^{message}.* in bad-{field}.npz$"):
            load_file(path)
    # flags written as 0/1 numbers read as the booleans they are
    np.savez(tmp_path / "ints.npz", **{**good, "terminals": good["terminals"].astype(np.int64)})
    assert load_file(tmp_path / "ints.npz").terminals.tolist() == tiny_discrete.terminals.tolist()


def test_from_transitions_refuses_a_flag_that_is_not_0_or_1():
    obs = np.zeros((3, 2), np.float32)
    with pytest.raises(DatasetError, match=r"^terminals is 0\.5 at row 2 .* in logs$"):
        Dataset.from_transitions(obs, [0, 1, 0], [0.0, 0, 1], obs, [0, 0, 0.5], [0, 0, 0],
                                 Discrete(2), origin="logs")


def test_minari_fields_of_the_wrong_kind_are_refused_by_name(tmp_path, tiny_discrete):
    def tampered(name, key, values):
        folder = write_minari(tiny_discrete, tmp_path / name)
        with h5py.File(folder / "data" / "main_data.hdf5", "a") as f:
            del f[f"episode_1/{key}"]
            f.create_dataset(f"episode_1/{key}", data=values)
        return folder

    cases = [
        ("terminations", np.array([0.0, 0.5]), r"terminations of episode 1 is 0\.5 at row 1 "),
        ("truncations", np.array([0, 7]), r"truncations of episode 1 is 7 at row 1 "),
        ("actions", np.array([1.0, 2.5]), r"actions of episode 1 is 2\.5 at row 1, not one of the space's values 0\.\.2"),
        ("rewards", np.array([b"a", b"b"]), r"rewards of episode 1 holds byte strings"),
    ]
    for i, (key, values, message) in enumerate(cases):
        with pytest.raises(DatasetError, match=f"^{message}.* in Minari dataset "):
            read_minari(tampered(f"m{i}", key, values))
