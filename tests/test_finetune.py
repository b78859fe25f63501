"""tether finetune's contracts on a one-state bandit: a stage's gate deploys a re-planned policy
only on evidence; a new policy that fails in the environment is rolled back; an interrupted run
resumes with every episode it collected and ends as an uninterrupted one; bad input is one line."""

import json

import gymnasium as gym
import numpy as np
import pytest

from helpers import assert_one_line_error, run_cli
from test_fit import KNOWN, bandit
from tether import pipeline as fitting
from tether.data.dataset import load_file
from tether.errors import ConfigError
from tether.finetune import finetune
from tether.ope import calibration

ONLY_SPIBB = fitting.Budget(steps=100, seeds=1, grid={"discrete": [], "tabular": [("spibb", {"n_wedge": 10})]},
                            fqe_steps=100, bootstrap=100, batch_size=32, hidden=(8, 8))
INTERRUPT = {"after": None}  # episodes the Interrupted bandit serves before it raises, like a Ctrl-C


class Bandit(gym.Env):
    """The log's bandit (test_fit.bandit) online: one step from observation [1, 0]; action 1
    pays `pays` (1 as in the log; 0 where the world has changed since it was logged), action 0
    pays 0."""

    def __init__(self, pays: float = 1.0):
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.pays = pays

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.asarray([1.0, 0.0], np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), float(self.pays if int(action) == 1 else 0.0), True, False, {}


class Interrupted(Bandit):
    served = 0

    def reset(self, *, seed=None, options=None):
        Interrupted.served += 1
        if INTERRUPT["after"] is not None and Interrupted.served > INTERRUPT["after"]:
            raise KeyboardInterrupt
        return super().reset(seed=seed, options=options)


for env_id, cls, kw in (("tether-test/Bandit-v0", Bandit, {}), ("tether-test/ChangedBandit-v0", Bandit, {"pays": 0.0}),
                        ("tether-test/InterruptedBandit-v0", Interrupted, {})):
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=cls, kwargs=kw)


@pytest.fixture(scope="module")
def fits(tmp_path_factory):
    """Two fits: on 40 episodes (action 1 too rare for N∧ = 10: fit keeps the behaviour) and on
    300 (fit deploys SPIBB, which always takes action 1)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(calibration, "COVERAGE", KNOWN)
    out = {}
    for n in (40, 300):
        folder = tmp_path_factory.mktemp("fit") / f"fit{n}"
        out[n] = (fitting.fit(bandit(n), budget=ONLY_SPIBB, out=folder, progress=False, quiet=True), bandit(n))
    mp.undo()
    assert out[40][0].decision == "behavior" and out[300][0].decision == "deploy", (out[40][0].reason, out[300][0].reason)
    return out


def run(fits, n, tmp_path, env="tether-test/Bandit-v0", **kw):
    fit, ds = fits[n]
    settings = dict(budget=120, stages=3, blocks=2, n_wedge=5, bootstrap=50, scratch=False, quiet=True)
    return finetune(fit.out, env, data=ds, out=tmp_path, **{**settings, **kw})


def test_a_stage_deploys_a_replanned_policy_only_on_evidence(fits, tmp_path):
    result = run(fits, 40, tmp_path / "ft", scratch=True)
    first, second, third = result.stages
    assert first["gate"]["decision"] == "start" and first["policy"] == "behaviour" and first["episodes"] == 40
    # 40 behaviour episodes more put action 1's count past N∧ = 5: the re-planned policy always
    # takes it, and on the held-out episodes its gain over the behaviour (which takes it 1 in 5) clears 0
    assert second["gate"]["decision"] == "deploy" and second["gate"]["gain_lower"] > 0, second["gate"]
    assert second["gate"]["planned_on"] + second["gate"]["decided_on"] == 80
    assert second["realised"] == 1.0 and second["rolled_back_after"] is None
    # re-planned again, the same policy: no gain over itself, so it stays
    assert third["gate"]["decision"] == "keep" and third["gate"]["gain_lower"] <= 0 < third["gate"]["gain_upper"] + 1e-9
    assert third["policy"] == "spibb-stage2" and third["realised"] == 1.0
    # every online episode is on disk, with the probability of the action taken by the policy acting
    files = sorted((tmp_path / "ft" / "episodes").glob("tether-*.parquet"))
    assert len(files) == 6 and sum(load_file(f).num_episodes for f in files) == 120
    late = load_file(tmp_path / "ft" / "episodes" / "tether-stage03-block01.parquet")
    assert np.all(late.actions == 1) and np.all(late.behavior_probs == 1.0)
    s = result.summary
    assert s["deployed"] == 1 and s["rollbacks"] == 0 and s["final"] == "spibb-stage2"
    # the start (the behaviour) earns 0.2 an episode in expectation, as the log shows; 80 of the
    # 120 online episodes earned 1
    assert s["start_value"] == pytest.approx(fits[40][0].behavior["value"])
    assert s["regret_vs_start"] < -50
    # from scratch: 40 uniform episodes first, then SPIBB on them alone (no gate)
    scratch = result.tracks["scratch"]
    assert scratch[0]["policy"] == "uniform" and scratch[1]["gate"]["decision"] == "deploy"
    earned = [sum(r["realised"] * r["episodes"] for r in rows) for rows in (scratch, result.stages)]
    assert earned[1] == pytest.approx(80 + 40 * first["realised"])
    assert s["regret_vs_scratch"] == pytest.approx(earned[0] - earned[1])
    saved = json.loads((tmp_path / "ft" / "finetune.json").read_text())
    assert saved["summary"] == s and saved["tracks"]["tether"] == result.stages
    assert "spibb-stage2" in (tmp_path / "ft" / "report.html").read_text()
    assert (tmp_path / "ft" / "report_files" / "stages.png").is_file()  # the markdown twin's figure
    # a second run into the folder is refused; with resume nothing is collected again
    with pytest.raises(ConfigError, match="already holds files"):
        run(fits, 40, tmp_path / "ft", scratch=True)
    stamps = {f: f.stat().st_mtime_ns for f in files}
    again = run(fits, 40, tmp_path / "ft", scratch=True, resume=True)
    assert again.tracks == result.tracks and {f: f.stat().st_mtime_ns for f in files} == stamps
    with pytest.raises(ConfigError, match="other settings.*margin"):
        run(fits, 40, tmp_path / "ft", scratch=True, resume=True, margin=0.5)


def test_a_new_policy_that_fails_online_is_rolled_back(fits, tmp_path):
    # the log says action 1 pays; in this environment it no longer does
    result = run(fits, 300, tmp_path / "ft", env="tether-test/ChangedBandit-v0")
    first = result.stages[0]
    behaviour_lower = fits[300][0].behavior["lower"]
    assert first["policy"].startswith("spibb") and first["rolled_back_after"] == 20, first
    assert first["deployed_after"] == "behaviour"
    second = load_file(tmp_path / "ft" / "episodes" / "tether-stage01-block02.parquet")
    assert set(np.unique(second.actions)) <= {0, 1} and np.all(second.behavior_probs < 1.0)
    assert first["realised"] < behaviour_lower
    assert result.summary["rollbacks"] >= 1 and result.summary["dip"] > 0.1
    assert "rolled back" in (tmp_path / "ft" / "report.html").read_text()


def test_an_interrupted_finetune_resumes_with_every_episode_it_collected(fits, tmp_path):
    whole = run(fits, 40, tmp_path / "whole", env="tether-test/InterruptedBandit-v0")
    Interrupted.served, INTERRUPT["after"] = 0, 50  # inside stage 2's first block
    try:
        with pytest.raises(KeyboardInterrupt):
            run(fits, 40, tmp_path / "cut", env="tether-test/InterruptedBandit-v0")
    finally:
        INTERRUPT["after"] = None
    kept = sorted(p.name for p in (tmp_path / "cut" / "episodes").iterdir())
    assert kept == ["tether-stage01-block01.parquet", "tether-stage01-block02.parquet"]
    resumed = run(fits, 40, tmp_path / "cut", env="tether-test/InterruptedBandit-v0", resume=True)
    assert resumed.tracks == whole.tracks and resumed.summary == whole.summary
    for f in sorted((tmp_path / "whole" / "episodes").iterdir()):
        a, b = load_file(f), load_file(tmp_path / "cut" / "episodes" / f.name)
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.rewards, b.rewards)


@pytest.mark.parametrize("extra, words", [
    (["--env", "CartPole-v1", "--budget", "40"], ["CartPole-v1", "observations of shape (4,)"]),
    (["--env", "tether-test/Bandit-v0", "--budget", "5"], ["budget 5", "stages × blocks"]),
    (["--env", "tether-test/Bandit-v0", "--budget", "40", "--margin", "-1"], ["--margin", "-1"]),
    (["--env", "NoSuchEnv-v9", "--budget", "40"], ["NoSuchEnv-v9"]),
])
def test_bad_input_is_one_line(fits, tmp_path, extra, words):
    fit, _ = fits[40]
    data = tmp_path / "log.parquet"
    bandit(40).save(data)
    proc = run_cli("finetune", fit.out, "--data", data, "--out", tmp_path / "ft", *extra)
    assert_one_line_error(proc, *words)
    assert not (tmp_path / "ft").exists()


def test_the_command_says_what_it_did(fits, tmp_path):
    fit, _ = fits[40]
    data = tmp_path / "log.parquet"
    bandit(40).save(data)
    proc = run_cli("finetune", fit.out, "--data", data, "--env", "tether-test/Bandit-v0", "--budget", "60",
                   "--stages", "2", "--blocks", "1", "--n-wedge", "5", "--no-scratch", "--out", tmp_path / "ft")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0].startswith("stages: 2, 1 new policies deployed, 0 rolled back, 60 online episodes"), lines
    assert lines[1].startswith("final: spibb-stage2") and lines[2] == f"report: {tmp_path / 'ft' / 'report.html'}"
    with pytest.raises(ConfigError, match="holds no decision.json"):
        finetune(tmp_path, "tether-test/Bandit-v0", 60, data=data)
    with pytest.raises(ConfigError, match="not the data the fit"):  # its held-out part would be unknown
        finetune(fit.out, "tether-test/Bandit-v0", 60, data=bandit(41), out=tmp_path / "other")
    assert not (tmp_path / "other").exists()
