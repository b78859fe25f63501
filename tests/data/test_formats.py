"""Parquet and .npz files: exact round trips, atomic saves, and clear refusals of bad files."""

import json
import os
from dataclasses import replace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tether.data import Dataset, DatasetError, Discrete, host, load_file
from tether.data.formats import npz, parquet, save

ARRAYS = (*npz.ARRAYS, "behavior_probs")


def assert_identical(a: Dataset, b: Dataset) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert x.dtype == y.dtype, name
        assert x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name
    assert a.action_space == b.action_space
    assert a.metadata == b.metadata


@pytest.fixture(params=["discrete", "discrete_without_probs", "continuous"])
def dataset(request, tiny_discrete, tiny_continuous) -> Dataset:
    if request.param == "discrete":
        return tiny_discrete
    if request.param == "discrete_without_probs":
        return replace(tiny_discrete, behavior_probs=None)
    return tiny_continuous


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("ext", ["parquet", "npz"])
def test_round_trip_is_exact(tmp_path, dataset, ext):
    path = dataset.save(tmp_path / f"d.{ext}")
    assert path == tmp_path / f"d.{ext}"
    back = load_file(path)
    assert_identical(back, dataset)
    assert back.origin == f"d.{ext}"
    assert back.observations.flags.writeable and back.actions.flags.writeable
    assert os.listdir(tmp_path) == [f"d.{ext}"]


def test_nested_metadata_survives(tmp_path, tiny_discrete):
    meta = {"source": "log", "gamma": 0.99, "nested": {"a": [1, 2.5, {"b": None, "c": True}]}}
    for ext in ("parquet", "npz"):
        back = load_file(tiny_discrete.with_metadata(**meta).save(tmp_path / f"m.{ext}"))
        assert back.metadata == meta


def test_parquet_to_npz_to_parquet_is_exact(tmp_path, dataset):
    first = load_file(dataset.save(tmp_path / "a.parquet"))
    second = load_file(first.save(tmp_path / "b.npz"))
    third = load_file(second.save(tmp_path / "c.parquet"))
    assert_identical(third, dataset)
    assert pq.read_table(tmp_path / "a.parquet").equals(pq.read_table(tmp_path / "c.parquet"))


def test_parquet_layout_is_one_row_per_step(tmp_path, tiny_discrete):
    table = pq.read_table(tiny_discrete.save(tmp_path / "d.parquet"))
    schema = table.schema
    assert schema.names == [
        "episode",
        "step",
        "observation",
        "action",
        "reward",
        "terminal",
        "timeout",
        "final_observation",
        "behavior_prob",
    ]
    assert schema.field("episode").type == pa.int64()
    assert schema.field("step").type == pa.int64()
    assert schema.field("action").type == pa.int64()
    assert schema.field("reward").type == pa.float32()
    assert schema.field("terminal").type == pa.bool_()
    for name in ("observation", "final_observation"):
        t = schema.field(name).type
        assert pa.types.is_fixed_size_list(t) and t.list_size == 2 and t.value_type == pa.float32()
    assert table.column("episode").to_pylist() == [0, 0, 0, 1, 1, 2, 2]
    assert table.column("step").to_pylist() == [0, 1, 2, 0, 1, 0, 1]
    assert table.column("final_observation").to_pylist() == [
        None,
        None,
        [100, 101],
        None,
        [102, 103],
        None,
        [104, 105],
    ]
    header = json.loads(schema.metadata[b"tether"])
    assert header == {
        "format_version": 1,
        "action_space": {"kind": "discrete", "n": 3},
        "metadata": tiny_discrete.metadata,
    }


def test_parquet_continuous_actions_are_fixed_size_lists(tmp_path, tiny_continuous):
    t = pq.read_schema(tiny_continuous.save(tmp_path / "c.parquet")).field("action").type
    assert pa.types.is_fixed_size_list(t) and t.list_size == 2 and t.value_type == pa.float32()


def test_parquet_with_many_row_groups_reads_back_exactly(tmp_path, tiny_discrete):
    table = pq.read_table(tiny_discrete.save(tmp_path / "one.parquet"))
    pq.write_table(table, tmp_path / "many.parquet", row_group_size=2)
    assert pq.ParquetFile(tmp_path / "many.parquet").num_row_groups == 4
    assert_identical(load_file(tmp_path / "many.parquet"), tiny_discrete)


def test_parquet_columns_load_aligned_for_the_device(tmp_path, tiny_continuous):
    """Every array the reader allocates starts on host.ALIGN bytes, the alignment at which the CPU
    backend takes a buffer without copying it; observations and final observations share one."""
    ds = load_file(tiny_continuous.save(tmp_path / "c.parquet"))
    for name in ("observations", "actions", "rewards", "terminals", "timeouts"):
        assert host.aligned(getattr(ds, name)), name
    assert ds.final_observations.base is ds.observations.base
    assert ds.final_observations.ctypes.data == ds.observations.ctypes.data + ds.observations.nbytes


@pytest.mark.parametrize("shape", [(0,), (0, 3), (1,), (7, 3), (5, 17)])
def test_host_arrays_are_aligned_and_as_aligned_copies_only_what_it_must(shape):
    for dtype in (np.float32, np.int64, bool):
        a = host.empty(shape, dtype)
        assert a.shape == shape and a.dtype == dtype and host.aligned(a)
    a = host.empty(shape, np.float32)
    a[...] = np.arange(a.size, dtype=np.float32).reshape(shape)
    assert host.as_aligned(a) is a
    converted = host.as_aligned(a, np.int32)
    assert converted.dtype == np.int32 and host.aligned(converted)
    np.testing.assert_array_equal(converted, a.astype(np.int32))
    off = host.empty(a.nbytes + 16, np.uint8)[16:].view(np.float32).reshape(shape)  # 16 bytes past
    off[...] = a
    assert not host.aligned(off) or off.size == 0
    copied = host.as_aligned(off)
    assert host.aligned(copied) and (copied is not off) == (off.size > 0)
    np.testing.assert_array_equal(copied, a)


def test_parquet_episode_numbers_need_not_be_contiguous(tmp_path, tiny_discrete):
    table = pq.read_table(tiny_discrete.save(tmp_path / "d.parquet"))
    table = table.set_column(0, "episode", pa.array([4, 4, 4, 9, 9, 12, 12], pa.int64()))
    pq.write_table(table, tmp_path / "gaps.parquet")
    assert load_file(tmp_path / "gaps.parquet").episode_starts.tolist() == [0, 3, 5]


def test_npz_lands_at_exactly_the_requested_name(tmp_path, tiny_discrete):
    # np.savez would append ".npz" to a bare file name; the atomic rename must not end up there.
    save(tiny_discrete, tmp_path / "d.NPZ")
    assert os.listdir(tmp_path) == ["d.NPZ"]
    assert_identical(load_file(tmp_path / "d.NPZ"), tiny_discrete)


# ---------------------------------------------------------------- atomic save


def _write_half_then_fail(exc: BaseException):
    def write(ds, file):
        file.write(b"PAR1 half a file")
        raise exc

    return write


@pytest.mark.parametrize(("module", "ext"), [(parquet, "parquet"), (npz, "npz")])
@pytest.mark.parametrize("exc", [RuntimeError("disk on fire"), KeyboardInterrupt()])
def test_failed_save_leaves_no_file_and_no_temp_file(
    tmp_path, monkeypatch, tiny_discrete, module, ext, exc
):
    monkeypatch.setattr(module, "write", _write_half_then_fail(exc))
    with pytest.raises(type(exc)):
        tiny_discrete.save(tmp_path / f"d.{ext}")
    assert os.listdir(tmp_path) == []


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch, tiny_discrete, tiny_continuous):
    path = tiny_discrete.save(tmp_path / "d.parquet")
    monkeypatch.setattr(parquet, "write", _write_half_then_fail(RuntimeError("disk on fire")))
    with pytest.raises(RuntimeError, match="disk on fire"):
        tiny_continuous.save(path)
    assert os.listdir(tmp_path) == ["d.parquet"]
    assert_identical(load_file(path), tiny_discrete)


@pytest.mark.parametrize("ext", ["parquet", "npz"])
def test_save_over_an_existing_file_replaces_it_fully(
    tmp_path, tiny_discrete, tiny_continuous, ext
):
    big = replace(
        tiny_discrete,
        metadata={"description": "x" * 100_000},
    )
    path = big.save(tmp_path / f"d.{ext}")
    big_size = path.stat().st_size
    tiny_continuous.save(path)
    assert path.stat().st_size < big_size / 10
    assert path.stat().st_size == tiny_continuous.save(tmp_path / f"fresh.{ext}").stat().st_size
    assert_identical(load_file(path), tiny_continuous)
    assert sorted(os.listdir(tmp_path)) == [f"d.{ext}", f"fresh.{ext}"]


def test_save_refuses_an_invalid_dataset_and_writes_nothing(tmp_path, tiny_discrete):
    tiny_discrete.rewards[0] = np.nan
    with pytest.raises(
        DatasetError, match=r"^rewards has 1 rows with NaN values \(first at row 0\)"
    ):
        tiny_discrete.save(tmp_path / "d.parquet")
    assert os.listdir(tmp_path) == []


def test_save_into_a_missing_folder(tmp_path, tiny_discrete):
    with pytest.raises(
        DatasetError, match=r"^cannot write .*nowhere/d\.npz: No such file or directory$"
    ):
        tiny_discrete.save(tmp_path / "nowhere" / "d.npz")


def test_save_refuses_metadata_json_cannot_hold(tmp_path, tiny_discrete):
    with pytest.raises(DatasetError, match=r"^metadata of tiny\.parquet cannot be stored as JSON"):
        tiny_discrete.with_metadata(gamma=np.float32(0.9)).save(tmp_path / "d.npz")
    assert os.listdir(tmp_path) == []


# ---------------------------------------------------------------- refusals


def test_unknown_extension(tmp_path, tiny_discrete):
    (tmp_path / "d.csv").write_text("a,b\n")
    with pytest.raises(
        DatasetError,
        match=r"^unknown dataset format '\.csv' for d\.csv; supported: \.parquet, \.npz, \.hdf5, \.h5$",
    ):
        load_file(tmp_path / "d.csv")
    with pytest.raises(DatasetError, match=r"^unknown dataset format '\(no extension\)' for d;"):
        tiny_discrete.save(tmp_path / "d")


def test_missing_file(tmp_path):
    path = tmp_path / "absent.parquet"
    with pytest.raises(DatasetError, match=rf"^no such file: {path}$"):
        load_file(path)


def test_truncated_parquet_names_the_file(tmp_path, tiny_discrete):
    path = tiny_discrete.save(tmp_path / "cut.parquet")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(
        DatasetError, match=r"^cut\.parquet is not a readable Parquet file: [^\n]+$"
    ):
        load_file(path)


def test_truncated_npz_names_the_file(tmp_path, tiny_discrete):
    path = tiny_discrete.save(tmp_path / "cut.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"^cut\.npz is not a readable \.npz file"):
        load_file(path)


def test_flipped_byte_in_parquet_data_fails_its_checksum(tmp_path):
    obs = np.arange(2000, dtype=np.float32).reshape(1000, 2)
    ds = Dataset.from_transitions(
        obs,
        np.zeros(1000, np.int64),
        np.ones(1000),
        np.concatenate([obs[1:], obs[:1]]),
        np.arange(1000) == 999,
        np.zeros(1000),
        Discrete(2),
    )
    path = ds.save(tmp_path / "flip.parquet")
    chunk = pq.ParquetFile(path).metadata.row_group(0).column(2)
    assert chunk.path_in_schema.startswith("observation")
    data = bytearray(path.read_bytes())
    start = chunk.dictionary_page_offset if chunk.has_dictionary_page else chunk.data_page_offset
    data[start + chunk.total_compressed_size - 1] ^= 0xFF  # the last byte of a data page body
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"^flip\.parquet is not a readable Parquet file: .*CRC"):
        load_file(path)


def test_parquet_without_tether_metadata(tmp_path):
    pq.write_table(pa.table({"observation": [1.0, 2.0]}), tmp_path / "plain.parquet")
    with pytest.raises(
        DatasetError, match=r"^plain\.parquet is a Parquet file without tether metadata"
    ):
        load_file(tmp_path / "plain.parquet")


def _rewrite(tmp_path, ds: Dataset, name: str, column: str, values: pa.Array | None):
    """Save ds, then replace (or drop, for None) one column, keeping the tether header."""
    table = pq.read_table(ds.save(tmp_path / "good.parquet"))
    i = table.schema.get_field_index(column)
    table = table.remove_column(i) if values is None else table.set_column(i, column, values)
    pq.write_table(table, tmp_path / name)
    return tmp_path / name


def test_parquet_observations_stored_as_strings(tmp_path, tiny_discrete):
    path = _rewrite(
        tmp_path, tiny_discrete, "str.parquet", "observation", pa.array(list("abcdefg"))
    )
    with pytest.raises(
        DatasetError,
        match=r"^column observation must be fixed_size_list<float32>, got string in str\.parquet$",
    ):
        load_file(path)


def test_parquet_rewards_stored_as_float64(tmp_path, tiny_discrete):
    path = _rewrite(tmp_path, tiny_discrete, "f64.parquet", "reward", pa.array(np.zeros(7)))
    with pytest.raises(
        DatasetError, match=r"^column reward must be float, got double in f64\.parquet$"
    ):
        load_file(path)


def test_parquet_missing_column(tmp_path, tiny_discrete):
    path = _rewrite(tmp_path, tiny_discrete, "gone.parquet", "timeout", None)
    with pytest.raises(DatasetError, match=r"^gone\.parquet has no column 'timeout'$"):
        load_file(path)


def test_parquet_null_rewards(tmp_path, tiny_discrete):
    rewards = pa.array([1.0, 0.0, 2.0, -1.0, None, 0.0, None], pa.float32())
    path = _rewrite(tmp_path, tiny_discrete, "null.parquet", "reward", rewards)
    with pytest.raises(
        DatasetError,
        match=r"^column reward is null at row 4, where it must be set, in null\.parquet$",
    ):
        load_file(path)


def test_parquet_episode_column_must_not_decrease(tmp_path, tiny_discrete):
    episode = pa.array([0, 0, 0, 2, 2, 1, 1], pa.int64())
    path = _rewrite(tmp_path, tiny_discrete, "order.parquet", "episode", episode)
    with pytest.raises(DatasetError, match=r"^column episode decreases at row 5 \(2 then 1\)"):
        load_file(path)


def test_parquet_rows_out_of_step_order(tmp_path, tiny_discrete):
    step = pa.array([0, 2, 1, 0, 1, 0, 1], pa.int64())
    path = _rewrite(tmp_path, tiny_discrete, "steps.parquet", "step", step)
    with pytest.raises(
        DatasetError,
        match=r"^column step is 2 at row 1, expected 1; rows must be stored in step order",
    ):
        load_file(path)


@pytest.mark.parametrize(
    ("mask", "message"),
    [
        ([True, False, False, True, False, True, False], "is set at row 1, where it must be null"),
        ([True, True, False, True, True, True, False], "is null at row 4, where it must be set"),
    ],
)
def test_parquet_final_observation_only_on_last_rows(tmp_path, tiny_discrete, mask, message):
    final = pa.FixedSizeListArray.from_arrays(
        pa.array(np.zeros(14, np.float32)), 2, mask=pa.array(mask)
    )
    path = _rewrite(tmp_path, tiny_discrete, "final.parquet", "final_observation", final)
    with pytest.raises(
        DatasetError, match=rf"^column final_observation {message}, in final\.parquet$"
    ):
        load_file(path)


def test_parquet_read_in_small_batches(tmp_path, monkeypatch, tiny_discrete, tiny_continuous):
    monkeypatch.setattr(parquet, "BATCH_ROWS", 2)
    for ds in (tiny_discrete, tiny_continuous):
        assert_identical(load_file(ds.save(tmp_path / "d.parquet")), ds)
    rewards = pa.array([1.0, 0.0, 2.0, -1.0, 0.5, None, 3.0], pa.float32())
    path = _rewrite(tmp_path, tiny_discrete, "null.parquet", "reward", rewards)
    with pytest.raises(
        DatasetError, match=r"^column reward is null at row 5, where it must be set"
    ):
        load_file(path)


def test_parquet_of_a_newer_format_version(tmp_path, tiny_discrete):
    table = pq.read_table(tiny_discrete.save(tmp_path / "d.parquet"))
    header = json.loads(table.schema.metadata[b"tether"])
    header["format_version"] = 2
    pq.write_table(
        table.replace_schema_metadata({b"tether": json.dumps(header)}), tmp_path / "new.parquet"
    )
    with pytest.raises(
        DatasetError, match=r"^new\.parquet has tether format_version 2; this tether reads up to 1$"
    ):
        load_file(tmp_path / "new.parquet")


def test_load_validates(tmp_path, tiny_discrete):
    rewards = pa.array([1.0, 0.0, np.nan, -1.0, 0.5, 0.0, 3.0], pa.float32())
    path = _rewrite(tmp_path, tiny_discrete, "nan.parquet", "reward", rewards)
    with pytest.raises(
        DatasetError,
        match=r"^rewards has 1 rows with NaN values \(first at row 2\) in nan\.parquet$",
    ):
        load_file(path)


def test_npz_missing_array(tmp_path, tiny_discrete):
    arrays = {name: getattr(tiny_discrete, name) for name in ARRAYS[:-1]}
    del arrays["rewards"]
    with open(tmp_path / "gone.npz", "wb") as f:
        np.savez(
            f,
            **arrays,
            tether_meta=np.array(
                json.dumps(
                    {
                        "format_version": 1,
                        "action_space": {"kind": "discrete", "n": 3},
                        "metadata": {},
                    }
                )
            ),
        )
    with pytest.raises(DatasetError, match=r"^gone\.npz has no array 'rewards'$"):
        load_file(tmp_path / "gone.npz")


def test_npz_without_tether_meta(tmp_path, tiny_discrete):
    np.savez(tmp_path / "plain.npz", **{name: getattr(tiny_discrete, name) for name in ARRAYS[:-1]})
    with pytest.raises(DatasetError, match=r"^plain\.npz has no 'tether_meta' entry"):
        load_file(tmp_path / "plain.npz")


def test_npz_refuses_pickled_arrays(tmp_path):
    np.savez(tmp_path / "pickled.npz", tether_meta=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DatasetError, match=r"^pickled\.npz is not a readable \.npz file"):
        load_file(tmp_path / "pickled.npz")


def test_npy_file_named_npz(tmp_path):
    with open(tmp_path / "single.npz", "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(DatasetError, match=r"^single\.npz holds a single \.npy array"):
        load_file(tmp_path / "single.npz")
