"""A held-out corpus of bad inputs, of the kinds issue 21 names but none of its examples and none
that other tests use: damaged and mistyped dataset files, tables and mappings, option values and
config files, run folders, environments and output paths. Each goes through the `tether` command
in-process and must be refused in one line with exit code 2, no traceback, and nothing written or
changed in any folder the command was given."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from helpers import assert_one_line_error
from helpers import run_cli as tether
from tether.envs.collect import rollouts

TINY = ["--steps", 20, "--chunk-size", 10, "--batch-size", 16, "--set", "hidden=8", "--no-diagnostics"]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """Small valid inputs the bad ones are made from: datasets and three trained runs."""
    root = tmp_path_factory.mktemp("world")
    w = {"root": root}
    cartpole = rollouts("CartPole-v1", episodes=4, seed=0, progress=False)
    w["discrete"] = cartpole.save(root / "cartpole.parquet")
    w["npz"] = cartpole.save(root / "cartpole.npz")
    meta = {k: v for k, v in cartpole.metadata.items() if k != "env_id"}
    w["no_env"] = replace(cartpole, metadata=meta).save(root / "no-env.parquet")
    pendulum = rollouts("Pendulum-v1", episodes=2, seed=0, max_episode_steps=30, progress=False)
    w["continuous"] = pendulum.save(root / "pendulum.parquet")
    for name, algo, data in (("run_d", "dqn", "discrete"), ("run_c", "bc", "continuous"),
                             ("run_no_env", "bc", "no_env")):
        w[name] = root / name
        proc = tether("train", "--algo", algo, "--dataset", w[data], "--out", w[name], *TINY)
        assert proc.returncode == 0, proc.stderr
    return w


def copy_run(w, name: str, tmp: Path) -> Path:
    dest = tmp / name
    shutil.copytree(w[name], dest, ignore=shutil.ignore_patterns(".lock"))
    return dest


def npz_with(w, tmp: Path, name: str, **changes) -> Path:
    """The discrete .npz with some arrays replaced (a `metadata` dict replaces the header's)."""
    with np.load(w["npz"]) as z:
        arrays = {k: z[k] for k in z.files}
    if "metadata" in changes:
        header = json.loads(str(arrays["tether_meta"]))
        header["metadata"] = changes.pop("metadata")
        arrays["tether_meta"] = np.array(json.dumps(header))
    arrays.update(changes)
    path = tmp / name
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def parquet_with(w, tmp: Path, name: str, column: str, values) -> Path:
    table = pq.read_table(w["discrete"])
    i = table.schema.get_field_index(column)
    table = table.set_column(i, column, pa.array(values))
    path = tmp / name
    pq.write_table(table.replace_schema_metadata(pq.read_schema(w["discrete"]).metadata), path)
    return path


CSV = "patient,day,hr,drug,outcome\na,0,80,x,0\na,1,81,y,1\nb,0,70,x,0\n"
MAPPING = 'episode = "patient"\nstep = "day"\nobs = ["hr"]\naction = "drug"\nreward = "outcome"\n'


def table_files(tmp: Path, csv: str | bytes = CSV, mapping: str | bytes = MAPPING) -> list:
    data, m = tmp / "log.csv", tmp / "map.toml"
    for path, text in ((data, csv), (m, mapping)):
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return ["dataset", "import-table", data, "--mapping", m, "--out", tmp / "out.parquet"]


def train_with(w, tmp: Path, *extra) -> list:
    return ["train", "--algo", "iql", "--dataset", w["discrete"], "--out", tmp / "new-run", "--steps", 1, *extra]


def config(tmp: Path, text: str | bytes, name: str = "c.toml") -> Path:
    path = tmp / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def folder(tmp: Path, name: str = "a-folder") -> Path:
    path = tmp / name
    path.mkdir()
    return path


# each case: (world, a fresh folder) -> (the command's arguments, fragments its one line names)
CASES = {
    # ------------------------------------------------------------------ dataset files
    "parquet rewards column of strings": lambda w, t: (
        ["dataset", "validate", parquet_with(w, t, "r.parquet", "reward", ["1.0"] * pq.read_metadata(
            w["discrete"]).num_rows)], ["reward", "r.parquet"]),
    "parquet fractional discrete actions": lambda w, t: (
        ["dataset", "validate", parquet_with(w, t, "a.parquet", "action", [0.5] * pq.read_metadata(
            w["discrete"]).num_rows)], ["action", "a.parquet"]),
    "npz with mismatched lengths": lambda w, t: (
        ["dataset", "validate", npz_with(w, t, "m.npz", rewards=np.zeros(5, np.float32))], ["rewards", "m.npz"]),
    "npz three-dimensional observations": lambda w, t: (
        ["dataset", "info", npz_with(w, t, "o.npz", observations=np.zeros((10, 2, 2), np.float32))],
        ["observations", "o.npz"]),
    "npz float episode starts": lambda w, t: (
        ["dataset", "validate", npz_with(w, t, "s.npz", episode_starts=np.zeros(4))], ["episode_starts"]),
    "npz final observations of another width": lambda w, t: (
        ["dataset", "validate", npz_with(w, t, "f.npz", final_observations=np.zeros((4, 3), np.float32))],
        ["final_observations"]),
    "npz metadata gamma a string": lambda w, t: (
        train_with({**w, "discrete": npz_with(w, t, "g.npz", metadata={"gamma": "abc"})}, t),
        ["metadata gamma", "g.npz"]),
    "npz metadata gamma above 1, audited": lambda w, t: (
        ["audit", npz_with(w, t, "g.npz", metadata={"gamma": 1.5})], ["metadata gamma", "g.npz", "1.5"]),
    "npz metadata gamma 0, estimated": lambda w, t: (
        ["ope", w["run_d"], "--dataset", npz_with(w, t, "g.npz", metadata={"gamma": 0}), "--method", "is"],
        ["metadata gamma", "g.npz"]),
    "zero-byte parquet": lambda w, t: (["dataset", "validate", config(t, b"", "e.parquet")], ["e.parquet"]),
    "zero-byte npz": lambda w, t: (["dataset", "info", config(t, b"", "e.npz")], ["e.npz"]),
    "random bytes named parquet": lambda w, t: (
        ["dataset", "validate", config(t, bytes(range(256)) * 4, "x.parquet")], ["x.parquet"]),
    "text named hdf5": lambda w, t: (["dataset", "validate", config(t, "hello", "x.hdf5")], ["x.hdf5"]),
    "a json file as a dataset": lambda w, t: (
        ["dataset", "validate", config(t, "{}", "x.json")], ["unknown dataset format", ".json"]),
    "a folder named like a dataset file": lambda w, t: (
        ["dataset", "info", folder(t, "set.parquet")], ["is a folder, not a dataset file"]),
    "a run folder as the dataset": lambda w, t: (
        ["train", "--algo", "bc", "--dataset", w["run_d"], "--out", t / "r", "--steps", 1],
        ["is a folder", "run folder"]),
    "a mistyped benchmark name": lambda w, t: (
        ["dataset", "info", "cartpole-mediun-v0"], ["did you mean cartpole-medium-v0"]),
    "a dataset path that does not exist": lambda w, t: (
        ["audit", t / "nowhere" / "d.parquet"], ["no such file", "d.parquet"]),
    # ------------------------------------------------------------------ tables and mappings
    "mapping with a nested table for a number": lambda w, t: (
        table_files(t, mapping=MAPPING + "num_actions = {n = 2}\n"), ["num_actions", "map.toml"]),
    "mapping of unicode garbage": lambda w, t: (
        table_files(t, mapping=b'episode = "\xff\xfe\x80"\n'), ["map.toml"]),
    "mapping metadata gamma a word": lambda w, t: (
        table_files(t, mapping=MAPPING + '[metadata]\ngamma = "high"\n'), ["gamma", "map.toml"]),
    "mapping obs a number": lambda w, t: (
        table_files(t, mapping=MAPPING.replace('obs = ["hr"]', "obs = 5")), ["obs", "map.toml"]),
    "csv reward that is a word": lambda w, t: (
        table_files(t, csv=CSV.replace("a,1,81,y,1", "a,1,81,y,lots")), ["outcome"]),
    "csv step that is a fraction": lambda w, t: (
        table_files(t, csv=CSV.replace("a,1,81", "a,1.5,81")), ["day"]),
    "csv of binary garbage": lambda w, t: (table_files(t, csv=bytes(range(256)) * 8), ["log.csv"]),
    "csv of zero bytes": lambda w, t: (table_files(t, csv=b""), ["log.csv"]),
    "import-table --out an existing folder": lambda w, t: (
        [*table_files(t)[:-1], folder(t, "out.parquet")], ["--out"]),
    "import-table --meta with an empty key": lambda w, t: ([*table_files(t), "--meta", "=0.9"], ["--meta"]),
    "import-table --timeout with a word for its value": lambda w, t: (
        [*table_files(t), "--timeout", "day>=soon"], ["soon"]),
    # ------------------------------------------------------------------ options and config files
    "--set with an empty value": lambda w, t: (train_with(w, t, "--set", "hidden="), ["hidden"]),
    "--set with an empty key": lambda w, t: (train_with(w, t, "--set", "=3"), ["--set"]),
    "--set a list with a blank": lambda w, t: (train_with(w, t, "--set", "learning_rate=1e-3,"), ["learning_rate"]),
    "--set a JSON object for a number": lambda w, t: (train_with(w, t, "--set", 'beta={"a": 1}'), ["beta"]),
    "config with a nested table for a number": lambda w, t: (
        train_with(w, t, "--config", config(t, "[batch_size]\nn = 5\n")), ["batch_size", "c.toml"]),
    "config of unicode garbage": lambda w, t: (
        train_with(w, t, "--config", config(t, b"seeds = 2 # \xff\xfe\n")), ["c.toml"]),
    "config [set] hidden a table": lambda w, t: (
        train_with(w, t, "--config", config(t, "[set]\nhidden = {a = 1}\n")), ["hidden", "c.toml"]),
    "config with an array of tables": lambda w, t: (
        train_with(w, t, "--config", config(t, "[[chunk_size]]\n[[chunk_size]]\n")), ["chunk_size"]),
    "config.json whose settings are a word": lambda w, t: (
        train_with(w, t, "--config", config(t, json.dumps({"algo": "bc", "algo_config": {}, "settings": "fast",
                                                           "spec": {}}), "config.json")), ["settings"]),
    "resume a run with another algorithm": lambda w, t: (
        ["train", "--algo", "bc", "--dataset", w["discrete"], "--out", copy_run(w, "run_d", t), "--resume", *TINY],
        ["cannot resume"]),
    "train --out an existing file": lambda w, t: (
        ["train", "--algo", "bc", "--dataset", w["discrete"], "--out", config(t, "x", "f"), "--steps", 1], ["--out"]),
    # ------------------------------------------------------------------ run folders
    "run with a garbage line inside metrics.jsonl": lambda w, t: (
        ["report", damage(copy_run(w, "run_d", t), "metrics.jsonl", lambda s: "{not json\n" + s),
         "--episodes", 0, "--out", t / "r.html"], ["metrics.jsonl", "line 1"]),
    "run whose metrics.jsonl holds a number per line": lambda w, t: (
        ["train", "--algo", "dqn", "--dataset", w["discrete"], "--resume", *TINY, "--steps", 30, "--out",
         damage(copy_run(w, "run_d", t), "metrics.jsonl", lambda s: "42\n" * 3)], ["metrics.jsonl"]),
    "run whose checkpoints folder is a file": lambda w, t: (
        ["train", "--algo", "dqn", "--dataset", w["discrete"], "--resume", *TINY, "--steps", 30, "--out",
         checkpoints_file(copy_run(w, "run_d", t))], ["checkpoints"]),
    "run whose config.json is cut short": lambda w, t: (
        ["evaluate", damage(copy_run(w, "run_d", t), "config.json", lambda s: s[: len(s) // 2]),
         "--env", "CartPole-v1", "--episodes", 1], ["config.json"]),
    "run whose config.json is empty": lambda w, t: (
        ["export", damage(copy_run(w, "run_d", t), "config.json", lambda s: ""), "--format", "numpy",
         "--out", t / "p.npz"], ["config.json"]),
    "run with a negative observation width": lambda w, t: (
        ["evaluate", edit_record(copy_run(w, "run_d", t), lambda r: r["spec"].update(obs_dim=-3)),
         "--env", "CartPole-v1"], ["obs_dim"]),
    "run record with zero seeds": lambda w, t: (
        ["evaluate", edit_record(copy_run(w, "run_d", t), lambda r: r["settings"].update(seeds=0)),
         "--env", "CartPole-v1"], ["seeds"]),
    "run whose only parameters are cut short": lambda w, t: (
        ["evaluate", truncate_state(copy_run(w, "run_d", t)), "--env", "CartPole-v1"], ["params.msgpack"]),
    "run with diagnostics.json of garbage": lambda w, t: (
        ["report", damage(copy_run(w, "run_d", t), "diagnostics.json", lambda s: "\x00\x01"),
         "--episodes", 0, "--out", t / "r.html"], ["diagnostics.json"]),
    "run with evaluation.json a list": lambda w, t: (
        ["report", damage(copy_run(w, "run_d", t), "evaluation.json", lambda s: "[1, 2]"),
         "--episodes", 0, "--out", t / "r.html"], ["evaluation.json"]),
    # ------------------------------------------------------------------ environments
    "evaluate a continuous run on a discrete env": lambda w, t: (
        ["evaluate", w["run_c"], "--env", "CartPole-v1", "--episodes", 1], ["CartPole-v1"]),
    "evaluate a discrete run on a continuous env": lambda w, t: (
        ["evaluate", w["run_d"], "--env", "MountainCarContinuous-v0", "--episodes", 1],
        ["discrete actions", "MountainCarContinuous-v0"]),
    "evaluate in an env version that does not exist": lambda w, t: (
        ["evaluate", w["run_d"], "--env", "CartPole-v99"], ["CartPole-v99"]),
    "evaluate in an env of an empty name": lambda w, t: (
        ["evaluate", w["run_d"], "--env", ""], ["cannot make environment ''"]),
    "evaluate with no env named anywhere": lambda w, t: (["evaluate", w["run_no_env"]], ["--env", "env_id"]),
    # ------------------------------------------------------------------ outputs
    "evaluate --json an existing folder": lambda w, t: (
        ["evaluate", w["run_d"], "--env", "CartPole-v1", "--json", folder(t)], ["--json"]),
    "export to an existing directory": lambda w, t: (
        ["export", w["run_d"], "--format", "numpy", "--out", folder(t, "p.npz")], ["--out"]),
    "export onnx to an .npz name": lambda w, t: (
        ["export", w["run_d"], "--format", "onnx", "--out", t / "p.npz"], ["p.npz", "onnx"]),
    "report --out an existing folder": lambda w, t: (
        ["report", w["run_d"], "--episodes", 0, "--out", folder(t, "r.html")], ["--out"]),
    "convert into an existing folder": lambda w, t: (
        ["dataset", "convert", w["discrete"], folder(t, "c.npz")], ["c.npz"]),
    "export-minari --out an existing file": lambda w, t: (
        ["dataset", "export-minari", w["discrete"], "--out", config(t, "x", "m")], ["--out"]),
    "lesson --out an existing file": lambda w, t: (["lesson", "--out", config(t, "x", "l")], ["--out"]),
    "audit --json an existing folder": lambda w, t: (["audit", w["discrete"], "--json", folder(t)], ["--json"]),
    "ope of a run on data of another action space": lambda w, t: (
        ["ope", w["run_d"], "--dataset", w["continuous"], "--method", "is"], ["observations", "pendulum.parquet"]),
    "ope with an empty method list": lambda w, t: (
        ["ope", w["run_d"], "--dataset", w["discrete"], "--gamma", 0.9, "--method", ""], ["method"]),
    "ope with a blank in the method list": lambda w, t: (
        ["ope", w["run_d"], "--dataset", w["discrete"], "--gamma", 0.9, "--method", "is,,wis"], ["method"]),
}

# inputs that look odd but are valid: accepted, and said where something was adjusted
ACCEPTED = {
    "a stray file named like a checkpoint": lambda w, t: (
        ["report", stray_checkpoint(copy_run(w, "run_d", t)), "--episodes", 0, "--out", t / "r.html"], "wrote"),
    "more neighbours than steps (the audit says the k it used)": lambda w, t: (
        ["audit", w["discrete"], "--neighbours", 100_000, "--json", "-"],
        f'"neighbours": {pq.read_metadata(w["discrete"]).num_rows},'),
}


def damage(run: Path, name: str, edit) -> Path:
    path = run / name
    path.write_text(edit(path.read_text() if path.is_file() else ""))
    return run


def edit_record(run: Path, edit) -> Path:
    record = json.loads((run / "config.json").read_text())
    edit(record)
    (run / "config.json").write_text(json.dumps(record))
    return run


def checkpoints_file(run: Path) -> Path:
    shutil.rmtree(run / "checkpoints")
    (run / "checkpoints").write_text("not a folder")
    return run


def stray_checkpoint(run: Path) -> Path:
    (run / "checkpoints" / "step_final.msgpack").write_bytes(b"\x80")
    return run


def truncate_state(run: Path) -> Path:
    shutil.rmtree(run / "checkpoints")
    data = (run / "params.msgpack").read_bytes()
    (run / "params.msgpack").write_bytes(data[: len(data) // 3])
    return run


def snapshot(*roots: Path) -> dict:
    """Every file under the roots with its size and modification time, and every folder (a run
    folder's .lock, which any command on it may create, aside)."""
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) if p.is_file() else "folder"
            for root in roots for p in root.rglob("*") if p.name != ".lock"}


@pytest.mark.parametrize("case", list(CASES))
def test_a_bad_input_is_one_line_exit_2_and_changes_nothing(case, world, tmp_path):
    args, fragments = CASES[case](world, tmp_path)
    before = snapshot(tmp_path, world["root"])
    proc = tether(*args)
    assert_one_line_error(proc, *fragments)
    assert snapshot(tmp_path, world["root"]) == before, "the failed command wrote or changed files"


@pytest.mark.parametrize("case", list(ACCEPTED))
def test_an_odd_but_valid_input_is_accepted(case, world, tmp_path):
    args, says = ACCEPTED[case](world, tmp_path)
    proc = tether(*args)
    assert proc.returncode == 0, proc.stderr
    assert says in proc.stdout
