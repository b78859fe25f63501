"""The `tether` command as a person uses it: its entry point in-process, real files, one-line errors.
(tests/test_end_to_end.py runs it as a real process.)"""

import json

import numpy as np
import pytest

from helpers import assert_one_line_error
from helpers import run_cli as tether
from tether.envs.collect import rollouts


@pytest.fixture(scope="module")
def cartpole_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "cartpole.parquet"
    rollouts("CartPole-v1", episodes=8, seed=0).save(path)
    return path


def test_dataset_info_validate_convert(cartpole_file, tmp_path):
    info = tether("dataset", "info", cartpole_file, "--json")
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["episodes"] == 8 and sum(summary["action_counts"]) == summary["steps"]
    table = tether("dataset", "info", cartpole_file)
    assert table.returncode == 0 and "episodes" in table.stdout
    assert tether("dataset", "validate", cartpole_file).returncode == 0
    npz = tmp_path / "copy.npz"
    conv = tether("dataset", "convert", cartpole_file, npz)
    assert conv.returncode == 0, conv.stderr
    again = json.loads(tether("dataset", "info", npz, "--json").stdout)
    assert again == summary


def test_train_then_evaluate(cartpole_file, tmp_path):
    run = tmp_path / "run"
    proc = tether("train", "--algo", "dqn", "--dataset", cartpole_file, "--steps", 200, "--seeds", 2,
                  "--out", run, "--chunk-size", 100, "--batch-size", 32, "--set", "hidden=16,16")
    assert proc.returncode == 0, proc.stderr
    assert "q_ood" in proc.stdout and "no divergence alarm (value bound [1, 100])" in proc.stdout
    assert (run / "params.msgpack").is_file() and (run / "config.json").is_file()
    assert json.loads((run / "diagnostics.json").read_text())["alarm"] == {"0": None, "1": None}
    resumed = tether("train", "--algo", "dqn", "--dataset", cartpole_file, "--steps", 300, "--seeds", 2,
                     "--out", run, "--chunk-size", 100, "--batch-size", 32, "--set", "hidden=16,16",
                     "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 300
    ev = tether("evaluate", run, "--env", "CartPole-v1", "--episodes", 2, "--json", tmp_path / "ev.json")
    assert ev.returncode == 0, ev.stderr
    assert "±" in ev.stdout and "normalized score" in ev.stdout
    saved = json.loads((tmp_path / "ev.json").read_text())
    assert len(saved["seeds"]) == 2
    for row in saved["seeds"]:  # CartPole's reference returns: random 23.8, expert 500
        assert row["normalized"] == pytest.approx(100 * (row["mean"] - 23.8) / (500 - 23.8))
    assert (run / "evaluation.json").read_text() == (tmp_path / "ev.json").read_text()  # for the report
    named = tether("evaluate", run, "--episodes", 1)  # the dataset's metadata names the environment
    assert named.returncode == 0, named.stderr
    assert "environment CartPole-v1: the one the run's dataset names" in named.stdout


def test_bad_input_is_one_line_and_exit_2(cartpole_file, tmp_path):
    assert_one_line_error(tether("dataset", "info", tmp_path / "missing.parquet"), "missing.parquet")
    assert_one_line_error(tether("train", "--algo", "nope", "--dataset", cartpole_file, "--steps", 1,
                                 "--out", tmp_path / "r"), "unknown algorithm 'nope'", "bc, bcq, cql, dqn, iql")
    assert_one_line_error(tether("train", "--algo", "bc", "--dataset", cartpole_file, "--steps", 0,
                                 "--out", tmp_path / "r"), "--steps")
    assert_one_line_error(tether("train", "--bogus"), "--bogus")
    assert_one_line_error(tether("train", "--algo", "bc", "--dataset", cartpole_file, "--steps", 1,
                                 "--out", tmp_path / "r", "--set", "lr=1"), "bc has no option lr")
    assert_one_line_error(tether("evaluate", tmp_path, "--env", "CartPole-v1"), "not a run folder")
    assert_one_line_error(tether("train", "--algo", "dqn", "--dataset", cartpole_file, "--steps", 1,
                                 "--out", tmp_path / "r", "--stop-on-divergence", "--no-diagnostics"),
                          "--stop-on-divergence needs the diagnostics")

    ds = rollouts("CartPole-v1", episodes=2, seed=0)
    ds.rewards[3] = np.nan
    bad = tmp_path / "bad.npz"
    np.savez(bad, observations=ds.observations, actions=ds.actions, rewards=ds.rewards)
    assert_one_line_error(tether("dataset", "validate", bad), "bad.npz")
    assert not (tmp_path / "r").exists()  # nothing half-written by the failed commands


def test_help_and_algos():
    assert tether("--help").returncode == 0
    proc = tether("algos")
    assert proc.returncode == 0 and "dqn" in proc.stdout and "bc" in proc.stdout
