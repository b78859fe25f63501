"""`tether ope` and `tether recommend` on the two-state MDP: tables, JSON, one-line errors."""

import json

import pytest

from helpers import assert_one_line_error, run_cli
from tether.cli import main
from tether.engine import train
from tether.envs import two_state as ts
from tether.envs.collect import rollouts
from tether.ope import calibration

# a coverage table of our own, not the benchmark's latest: the count model calibrated for tabular data
KNOWN = {"tabular": {"model": (0.97, 100)}, "features": {}, "continuous": {}}


@pytest.fixture
def known_coverage(monkeypatch):
    monkeypatch.setattr(calibration, "COVERAGE", KNOWN)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("ope")
    data = ts.dataset(100, 0)
    data.save(root / "two.parquet")
    # BC's greedy policy takes a1 everywhere: the conservative policy
    train(data, "bc", {"hidden": (16, 16)}, steps=300, batch_size=32, chunk_size=100, out=root / "bc",
          progress=False)
    rollouts("CartPole-v1", episodes=3, seed=0, metadata={"gamma": 0.99}).save(root / "cartpole.parquet")
    return root


def test_ope_json_and_table(files, capsys):
    main(["ope", str(files / "bc"), "--dataset", str(files / "two.parquet"), "--fqe-steps", "500",
          "--fqe-bootstrap", "2", "--bootstrap", "50", "--json", "-"])
    out = json.loads(capsys.readouterr().out)
    assert out["behavior_model"].startswith("estimated: action frequencies")
    (pol,) = out["policies"]
    assert pol["policy"] == "bc/seed0"
    est = pol["estimates"]
    assert set(est) == {"is", "pdis", "wis", "cwpdis", "fqe", "dr", "wdr", "model"}
    assert est["model"]["value"] == pytest.approx(0.9) and est["wis"]["value"] == pytest.approx(0.9)
    assert est["is"]["details"]["bootstrap"] == 50
    main(["ope", str(files / "bc"), "--dataset", str(files / "two.parquet"), "--method", "wis,model"])
    table = capsys.readouterr().out
    assert "bc/seed0" in table and "wis" in table and "behaviour's observed discounted return" in table
    assert "pdis" not in table


def test_recommend_json_file(files, tmp_path, capsys, known_coverage):
    path = tmp_path / "gate.json"
    main(["recommend", str(files / "bc"), "--dataset", str(files / "two.parquet"), "--method", "model",
          "--json", str(path)])
    printed = capsys.readouterr().out
    assert "RECOMMEND bc/seed0" in printed
    rec = json.loads(path.read_text())
    assert rec["deploy"] and rec["choice"] == "bc/seed0" and rec["method"] == "model"
    assert rec["candidates"][0]["lower"] > rec["behavior_value"]
    assert rec["reason"].startswith("Deploy bc/seed0")


def test_recommend_margin_keeps_behaviour(files, capsys, known_coverage):
    main(["recommend", str(files / "bc"), "--dataset", str(files / "two.parquet"), "--method", "model",
          "--margin", "0.1", "--json", "-"])
    rec = json.loads(capsys.readouterr().out)
    assert not rec["deploy"] and rec["reason"].startswith("Keep the behaviour policy")


def test_mismatched_run_and_dataset_is_one_line(files):
    proc = run_cli("ope", files / "bc", "--dataset", files / "cartpole.parquet")
    assert_one_line_error(proc, "tether: error: run ", "observations of 2 values")


def test_ope_with_env_reports_truth_and_selection(files, capsys):
    cp = files / "cartpole.parquet"
    train(tether_load(cp), "bc", {"hidden": (8,)}, steps=100, seeds=2, batch_size=32, chunk_size=100,
          out=files / "cp-bc", progress=False)
    main(["ope", str(files / "cp-bc"), "--dataset", str(cp), "--method", "pdis,wis", "--bootstrap", "20",
          "--env", "CartPole-v1", "--episodes", "2", "--json", "-"])
    out = json.loads(capsys.readouterr().out)
    sel = out["selection"]
    assert set(sel["true"]) == {"cp-bc/seed0", "cp-bc/seed1"}
    assert all(t["episodes"] == 2 and 0 < t["discounted"] <= t["return"] for t in sel["true"].values())
    assert {"spearman", "regret@1", "ranking"} <= set(sel["methods"]["pdis"])


def tether_load(path):
    from tether import load

    return load(path)
