"""Run configs: `tether train --config run.toml` takes every train option, the command line
overrides the file, and `--config RUN/config.json` repeats a run bit for bit."""

import json

import flax.serialization
import jax
import numpy as np
import pytest

from tether.cli import main
from tether.cli import train as train_command
from tether.data import Dataset, Discrete


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    rng = np.random.default_rng(0)
    n = 300
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    term = np.zeros(n, bool)
    term[29::30] = True
    ds = Dataset.from_transitions(obs, rng.integers(0, 2, n), rng.normal(size=n), np.roll(obs, -1, 0),
                                  term, np.zeros(n, bool), Discrete(2), metadata={"gamma": 0.9})
    path = tmp_path_factory.mktemp("data") / "logs.parquet"
    ds.save(path)
    return path


def run_cli(argv):
    try:
        main([str(a) for a in argv])
    except SystemExit as e:
        return e.code
    return 0


def one_line_error(capsys, argv) -> str:
    capsys.readouterr()
    assert run_cli(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tether: error: "), lines
    return lines[0]


def leaves(run_dir):
    """Every array of a run's final state, read straight from its params.msgpack."""
    state = flax.serialization.msgpack_restore((run_dir / "params.msgpack").read_bytes())
    return [np.asarray(x) for x in jax.tree.leaves(state)]


TOML = """
algo = "bc"
dataset = "{data}"
steps = 999           # overridden on the command line below
seeds = 2
seed = 3
out = "{out}"
resume = false
batch-size = 16       # the option's own spelling works as well as batch_size
chunk_size = 40
checkpoint_every = 40
stop_on_divergence = true
no_diagnostics = false
stream = false        # a file in memory; window and block apply to a streamed dataset only
window = 262144
block = 16384

[set]
hidden = [8, 8]
learning_rate = 0.01
"""


def test_toml_then_repeat_from_the_run_folder(data_file, tmp_path, capsys):
    toml = tmp_path / "run.toml"
    toml.write_text(TOML.format(data=data_file, out=tmp_path / "first"))
    # every train option has a key, and this file uses each of them
    keys = {max(p.opts, key=len).lstrip("-").replace("-", "_") for p in train_command.params} - {"config"}
    used = {line.split("=")[0].strip().replace("-", "_") for line in TOML.splitlines() if "=" in line}
    assert keys - {"set"} <= used

    assert run_cli(["train", "--config", toml, "--steps", 80, "--set", "learning_rate=0.02"]) == 0, \
        capsys.readouterr().err
    first = tmp_path / "first"
    saved = json.loads((first / "config.json").read_text())
    # the run folder keeps the resolved config: file, command line over it, and defaults
    expected = {"steps": 80, "seeds": 2, "seed": 3, "batch_size": 16, "chunk_size": 40,
                "checkpoint_every": 40}
    assert {k: saved["settings"][k] for k in expected} == expected
    assert saved["algo_config"] == {"hidden": [8, 8], "learning_rate": 0.02}
    assert len(list((first / "checkpoints").glob("step_*.msgpack"))) == 2

    assert run_cli(["train", "--config", first / "config.json", "--out", tmp_path / "again"]) == 0, \
        capsys.readouterr().err
    again = tmp_path / "again"
    assert json.loads((again / "config.json").read_text())["settings"] == saved["settings"]
    assert saved["diagnostics"] == {"enabled": True, "stop_on_divergence": True}
    assert json.loads((again / "config.json").read_text())["diagnostics"] == saved["diagnostics"]
    a, b = leaves(first), leaves(again)
    assert len(a) == len(b) > 0
    assert all(x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert (first / "params.msgpack").read_bytes() == (again / "params.msgpack").read_bytes()


@pytest.mark.parametrize(("text", "fragments"), [
    ('algo = "bc"\nstep = 10\n', ["unknown key 'step'", "steps"]),
    ('algo = "bc"\nsteps = 1.5\n', ["key steps must be an integer, got 1.5"]),
    ('algo = "bc"\nsteps = 0\n', ["key steps", "0 is not in the range"]),
    ('algo = "bc"\nresume = "yes"\n', ["key resume must be true or false"]),
    ('algo = "nope"\n', ["key algo", "unknown algorithm 'nope'"]),
    ('algo = "bc"\nset = 3\n', ["key set must be a table"]),
    ('algo = "bc"\nsteps = 5\nout = "r"\ndataset = "x"\n[set]\nlr = 1\n', ["key set", "bc has no option lr"]),
    ('algo = \n', ["is not valid TOML"]),
])
def test_bad_config_is_one_line_naming_file_and_key(text, fragments, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    line = one_line_error(capsys, ["train", "--config", path])
    assert str(path) in line
    for f in fragments:
        assert f in line, line
    assert not (tmp_path / "r").exists()


def test_bad_run_record_and_changed_dataset(data_file, tmp_path, capsys):
    record = {"algo": "bc", "algo_config": {"hidden": [8]}, "settings": {"steps": 5, "warmup": 3},
              "spec": {"obs_dim": 3, "action_space": {"kind": "discrete", "n": 2}},
              "dataset": {"path": str(data_file), "sha256": "0" * 64}}
    path = tmp_path / "config.json"
    path.write_text(json.dumps(record))
    line = one_line_error(capsys, ["train", "--config", path, "--out", tmp_path / "r"])
    assert str(path) in line and "key settings: unknown key 'warmup'" in line
    # every part of the record is read through the typed run record, and its errors name the key
    for damage, fragment in (({"spec": None}, "not a tether run config (no 'spec')"),
                             ({"algo_config": {"hidden": "wide"}}, "bc option hidden must be"),
                             ({"algo": "nope"}, "unknown algorithm 'nope'"),
                             ({"settings": {"steps": 0}}, "steps must be an integer >= 1, got 0")):
        broken = {k: v for k, v in {**record, "settings": {"steps": 5}, **damage}.items() if v is not None}
        path.write_text(json.dumps(broken))
        line = one_line_error(capsys, ["train", "--config", path, "--out", tmp_path / "r"])
        assert str(path) in line and fragment in line, line
    path.write_text("{}")
    assert "is not a tether run config (no 'algo', 'algo_config', 'settings', 'spec')" in one_line_error(
        capsys, ["train", "--config", path])
    # a repeat reads the dataset it names and refuses it when it is no longer the same data
    del record["settings"]["warmup"]
    path.write_text(json.dumps(record))
    line = one_line_error(capsys, ["train", "--config", path, "--out", tmp_path / "r"])
    assert "is not the dataset" in line and str(path) in line
    assert not (tmp_path / "r").exists()
    path.write_text("{not json")
    assert "is not valid JSON" in one_line_error(capsys, ["train", "--config", path])
