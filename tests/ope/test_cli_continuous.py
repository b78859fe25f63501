"""`tether ope` and `tether recommend` on a continuous run (a few Pendulum episodes): every
estimator answers or refuses in words, never NaN; misuse is one line and exit code 2."""

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from tether.cli import main
from tether.engine import train
from tether.envs.collect import rollouts
from tether.ope import calibration
from tether.ope import continuous as c

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_algos_continuous import pendulum_controller  # noqa: E402

FAST = ["--fqe-steps", "100", "--fqe-bootstrap", "2", "--bootstrap", "20"]
# a coverage table of our own, not the benchmark's latest: fqe calibrated for continuous actions, pdis unmeasured
KNOWN = {"tabular": {}, "features": {}, "continuous": {"fqe": (0.95, 50)}}


@pytest.fixture
def known_coverage(monkeypatch):
    monkeypatch.setattr(calibration, "COVERAGE", KNOWN)


@pytest.fixture(scope="module", autouse=True)
def behaviour_fitted_once():
    """Every command below fits the same Gaussian BC behaviour model (3 000 updates, seeded) on the
    same Pendulum data: the first fit is kept and handed out again, a copy each time. The fit is
    deterministic, so each command sees the numbers it would have fitted itself."""
    fit, kept = c.behavior_model, {}

    def once(dataset, steps=3000, seed=0, hidden=(64, 64)):
        rows = (dataset.observations, dataset.actions, dataset.rewards, dataset.terminals, dataset.timeouts)
        key = (hashlib.sha256(b"".join(np.ascontiguousarray(x).tobytes() for x in rows)).hexdigest(),
               dataset.action_space, steps, seed, tuple(hidden))
        if key not in kept:
            kept[key] = fit(dataset, steps, seed, hidden)
        return tuple(np.copy(x) for x in kept[key])

    patch = pytest.MonkeyPatch()
    patch.setattr(c, "behavior_model", once)
    yield kept
    patch.undo()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cope")
    data = rollouts("Pendulum-v1", pendulum_controller(1.0), episodes=3, seed=0, metadata={"gamma": 0.97})
    data.save(root / "pendulum.parquet")
    # batch 32 and no extrapolation monitors (which nothing here reads): the runs only have to be runs
    for algo in ("bc", "sac", "td3bc"):
        train(data, algo, {"hidden": (16, 16)}, steps=200, batch_size=32, chunk_size=100, out=root / algo,
              progress=False, diagnostics=False)
    train(data, "bc", {"hidden": (16, 16), "policy": "gaussian"}, steps=1000, batch_size=32, chunk_size=500,
          out=root / "gbc", progress=False, diagnostics=False)
    return root


def finite_or_none(estimates: dict) -> bool:
    return all(x is None or np.isfinite(x) for e in estimates.values() for x in (e["value"], e["lower"], e["upper"]))


def test_ope_on_a_continuous_run(files, capsys):
    main(["ope", str(files / "bc"), "--dataset", str(files / "pendulum.parquet"), *FAST, "--json", "-"])
    out = json.loads(capsys.readouterr().out)
    assert out["behavior_model"].startswith("estimated: a fitted Gaussian")
    assert "σ = 0.1 in unit actions (0.2 in action units)" in out["notes"][0]
    (pol,) = out["policies"]
    est = pol["estimates"]
    assert set(est) == {"is", "pdis", "wis", "cwpdis", "fqe", "dr", "wdr", "model"}
    assert finite_or_none(est)
    assert est["fqe"]["supported"] and est["fqe"]["details"]["policy"] == "the deterministic policy itself"
    assert "Gaussian smoothing" in est["pdis"]["details"]["policy"]
    assert not est["model"]["supported"] and "discrete actions" in est["model"]["unsupported"]
    for m in ("is", "wis"):  # 200 steps of density ratios: collapsed weights are refused in words
        e = est[m]
        assert e["supported"] or "underflows to 0" in e["unsupported"], e
    assert pol["overlap"]["checked"] and pol["overlap"]["model"] == "gaussian"


def test_smoothing_zero_leaves_fqe_alone(files, capsys):
    main(["ope", str(files / "bc"), "--dataset", str(files / "pendulum.parquet"), *FAST, "--smoothing", "0",
          "--json", "-"])
    est = json.loads(capsys.readouterr().out)["policies"][0]["estimates"]
    assert est["fqe"]["supported"] and finite_or_none(est)
    for m in ("is", "pdis", "wis", "cwpdis", "dr", "wdr"):
        assert not est[m]["supported"] and "deterministic" in est[m]["unsupported"], m


def test_recommend_on_a_continuous_run(files, capsys, known_coverage):
    main(["recommend", str(files / "bc"), "--dataset", str(files / "pendulum.parquet"), *FAST,
          "--method", "fqe"])
    out = capsys.readouterr().out
    assert "RECOMMEND" in out and "evaluated: bc/seed0: FQE evaluates the deterministic policy" in out


def test_stochastic_evaluates_the_sac_actors_own_tanh_gaussian(files, capsys):
    main(["ope", str(files / "sac"), "--dataset", str(files / "pendulum.parquet"), *FAST, "--stochastic",
          "--json", "-"])
    out = json.loads(capsys.readouterr().out)
    words = "sac/seed0: the actor's own stochastic policy (sac: a Gaussian policy squashed into the action bounds by tanh)"
    assert out["notes"][0].startswith(words)
    est = out["policies"][0]["estimates"]
    assert finite_or_none(est)
    fqe = est["fqe"]  # 200 updates of naive SAC leave a few actions off the data: then refused, in words
    assert fqe["details"]["policy"] == "the stochastic policy, sampled actions backed up"
    assert fqe["supported"] or ("the data cannot price them" in fqe["unsupported"]
                                and np.isfinite(fqe["details"]["unsupported_value"])), fqe
    assert est["pdis"]["details"]["policy"].startswith(words)
    for m in ("is", "pdis", "wis", "cwpdis", "dr", "wdr"):  # weights exist: never the deterministic refusal
        e = est[m]
        reasons = ("underflows to 0", "overflow", "the data cannot price them",  # and weights too thin to read:
                   "of the 3 episodes, fewer than 30", "has no width while its weights are worth")
        assert e["supported"] or any(r in e["unsupported"] for r in reasons), (m, e)
    for m in ("pdis", "cwpdis"):  # their weights were formed and gave a number: 3 episodes are too few for it
        e = est[m]
        assert "of the 3 episodes, fewer than 30" in e["unsupported"], e
        assert np.isfinite(e["details"]["unsupported_value"]) and 0 < e["details"]["ess_basis"] <= 3
    # the deterministic reading of the same run is another policy: FQE backs up tanh(loc) there
    main(["ope", str(files / "sac"), "--dataset", str(files / "pendulum.parquet"), *FAST, "--method", "fqe",
          "--json", "-"])
    mode = json.loads(capsys.readouterr().out)["policies"][0]["estimates"]["fqe"]
    assert mode["details"]["policy"] == "the deterministic policy itself"


def test_recommending_a_stochastic_actor_says_how_to_deploy_it(files, capsys, known_coverage):
    # a margin far below the behaviour lets the candidate pass, so that the reason is the deploy one
    main(["recommend", str(files / "gbc"), "--dataset", str(files / "pendulum.parquet"), *FAST, "--stochastic",
          "--method", "fqe", "--margin", "-100000", "--json", "-"])
    rec = json.loads(capsys.readouterr().out)
    assert rec["deploy"] and rec["choice"] == "gbc/seed0" and rec["method"] == "fqe", rec["candidates"]
    assert "the value of gbc/seed0's stochastic actor: tether's act and export give its mode" in rec["reason"]
    # pdis was never measured here: only --allow-unmeasured lets it decide, and on 3 episodes
    # per-decision IS's weights are worth about one, so the gate refuses to read its interval
    with pytest.raises(SystemExit) as refused:
        main(["recommend", str(files / "gbc"), "--dataset", str(files / "pendulum.parquet"), *FAST,
              "--stochastic", "--method", "pdis", "--margin", "-100000"])
    assert refused.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pdis's intervals have not been shown to cover" in err[0] and "use fqe" in err[0]
    main(["recommend", str(files / "gbc"), "--dataset", str(files / "pendulum.parquet"), *FAST, "--stochastic",
          "--method", "pdis", "--allow-unmeasured", "--margin", "-100000", "--json", "-"])
    rec = json.loads(capsys.readouterr().out)
    assert not rec["deploy"] and "of the 3 episodes, fewer than 30" in rec["candidates"][0]["why"]


@pytest.mark.parametrize("run, extra, words", [
    ("bc", ["--stochastic"], "(bc) has a deterministic actor, with no density at the logged actions"),
    ("td3bc", ["--stochastic"], "(td3bc) has a deterministic actor, with no density at the logged actions"),
    ("bc", ["--behavior", "counts"], "behaviour counts need discrete actions"),
])
def test_misuse_is_one_line(files, capsys, run, extra, words):
    with pytest.raises(SystemExit) as exit_info:
        main(["ope", str(files / run), "--dataset", str(files / "pendulum.parquet"), *FAST, *extra])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tether: error: ") and words in err[0]


@pytest.mark.slow  # fits the check's 20 000-update dynamics model (about 50 s); tests/ope/test_shift.py checks the check
def test_state_shift_is_printed_and_in_the_json(files, capsys):
    args = ["ope", str(files / "bc"), "--dataset", str(files / "pendulum.parquet"), *FAST, "--method", "wis",
            "--state-shift"]
    main([*args, "--json", "-"])
    (pol,) = json.loads(capsys.readouterr().out)["policies"]
    r = pol["state_shift"]
    assert r["checked"] and r["horizon"] == 34 and r["starts"] == 3  # 1 / (1 − 0.97), 3 episodes
    assert 0.0 <= r["off_data"] <= 1.0 and len(r["off_data_by_step"]) == 34 and np.isfinite(r["model_loss"])
    main(args)
    out = " ".join(capsys.readouterr().out.split())
    assert "state shift of bc/seed0: " in out and "the behaviour's nearest-neighbour clone: " in out
