"""tether fit's contracts on tiny data: the split is disjoint and seeded, bad data is refused in
one line, the three decisions follow their rule, a fit writes its decision, report and policy,
and a resumed fit reuses what finished."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from helpers import assert_one_line_error, one_state, run_cli
from tether import pipeline as fitting
from tether.data import Dataset, DatasetError, Discrete
from tether.errors import ConfigError
from tether.ope import calibration

TINY = fitting.Budget(steps=400, seeds=1, grid={"discrete": [("bc", {}), ("cql", {"alpha": 0.1})],
                                                "tabular": [("spibb", {"n_wedge": 10})]},
                      fqe_steps=200, bootstrap=100, batch_size=32, hidden=(16, 16))
# a coverage table of our own, not the benchmark's latest: for tabular data wdr (first in fit's
# preference) measured on too few cases, the count model calibrated
KNOWN = {"tabular": {"wdr": (0.95, 12), "model": (0.97, 100)}, "features": {}, "continuous": {}}


@pytest.fixture
def known_coverage(monkeypatch):
    monkeypatch.setattr(calibration, "COVERAGE", KNOWN)


def bandit(episodes: int = 90, seed: int = 0) -> Dataset:
    """One-step episodes from one state: the behaviour takes action 0 (reward 0) 4 times in 5 and
    action 1 (reward 1) once, with its probabilities logged. Cloning it picks 0; valuing the data
    picks 1."""
    rng = np.random.default_rng(seed)
    obs = np.tile(np.asarray([[1.0, 0.0]], np.float32), (episodes, 1))  # one state: a counts model of π_b
    actions = (rng.random(episodes) < 0.2).astype(np.int64)
    rewards = actions.astype(np.float32)
    probs = np.where(actions == 1, 0.2, 0.8).astype(np.float32)
    ends = np.ones(episodes, bool)
    return Dataset.from_transitions(obs, actions, rewards, np.zeros_like(obs), ends, np.zeros(episodes, bool),
                                    Discrete(2), behavior_probs=probs, metadata={"gamma": 0.99},
                                    origin="bandit")


def test_split_is_a_seeded_partition_of_the_episodes():
    ds = bandit(101)
    parts = fitting.split_episodes(ds, seed=3)
    every = np.concatenate(list(parts.values()))
    assert sorted(every.tolist()) == list(range(101))  # disjoint and complete
    assert [len(parts[k]) for k in ("train", "select", "test")] == [71, 10, 20]
    again = fitting.split_episodes(ds, seed=3)
    assert all(np.array_equal(parts[k], again[k]) for k in parts)
    assert not np.array_equal(parts["test"], fitting.split_episodes(ds, seed=4)["test"])
    sub = ds.select_episodes(parts["test"])
    assert sub.num_episodes == 20 and np.array_equal(sub.actions, ds.actions[parts["test"]])
    assert np.array_equal(sub.behavior_probs, ds.behavior_probs[parts["test"]])


def test_select_episodes_keeps_each_episode_whole(tiny_discrete):
    picked = [tiny_discrete.num_episodes - 1, 0]
    sub = tiny_discrete.select_episodes(picked)
    assert sub.num_episodes == 2
    lengths = tiny_discrete.episode_lengths
    assert sub.episode_lengths.tolist() == [lengths[-1], lengths[0]]
    last = slice(int(tiny_discrete.episode_starts[-1]), None)
    assert np.array_equal(sub.observations[: lengths[-1]], tiny_discrete.observations[last])
    assert np.array_equal(sub.final_observations, tiny_discrete.final_observations[picked])
    with pytest.raises(DatasetError, match="no episode"):
        tiny_discrete.select_episodes([tiny_discrete.num_episodes])


def test_data_that_cannot_support_a_conclusion_is_refused(tmp_path):
    with pytest.raises(DatasetError, match="needs at least 30"):
        fitting.check_data(bandit(20))
    flat = bandit(60)
    flat = Dataset.from_transitions(flat.observations, flat.actions, np.zeros(60, np.float32),
                                    np.zeros_like(flat.observations), np.ones(60, bool), np.zeros(60, bool),
                                    Discrete(2), metadata={"gamma": 0.99}, origin="flat")
    with pytest.raises(DatasetError, match="same return"):
        fitting.check_data(flat)
    path = flat.save(tmp_path / "flat.parquet")
    assert_one_line_error(run_cli("fit", path, "--out", tmp_path / "f"), "same return", "flat.parquet")
    assert not (tmp_path / "f").exists()
    assert_one_line_error(run_cli("fit", path, "--budget", "huge"), "--budget")


def row(name, value, lower, usable=True):
    return {"policy": name, "value": value, "lower": lower, "upper": value + (value - lower), "usable": usable}


def test_the_three_decisions_follow_their_rule():
    behavior = {"value": 0.5}
    decision, reason = fitting.decision_of(row("cql/seed0", 0.8, 0.7), row("bc/seed0", 0.6, 0.55), behavior, 0.95)
    assert decision == "deploy" and "cql/seed0" in reason and "0.7" in reason
    # RL's lower bound above the behaviour but not above BC's estimate: BC, which beats the behaviour
    decision, reason = fitting.decision_of(row("cql/seed0", 0.8, 0.58), row("bc/seed0", 0.6, 0.55), behavior, 0.95)
    assert decision == "bc" and "bc/seed0" in reason
    # an RL estimate the data cannot support never deploys, whatever its value
    decision, _ = fitting.decision_of(row("cql/seed0", 9.0, 8.0, usable=False), row("bc/seed0", 0.6, 0.55),
                                      behavior, 0.95)
    assert decision == "bc"
    decision, reason = fitting.decision_of(row("cql/seed0", 0.55, 0.45), row("bc/seed0", 0.52, 0.4), behavior, 0.95)
    assert decision == "behavior" and "0.45" in reason
    assert fitting.decision_of(None, None, behavior, 0.95)[0] == "behavior"


def test_a_paired_gain_decides_where_the_candidates_have_one():
    behavior = {"value": 0.78}
    # its own lower bound is below the behaviour's observed value, but on the same resampled
    # episodes it is above the behaviour by at least 0.01: deploy
    rl = {**row("spibb/seed0", 0.81, 0.77), "gain": 0.03, "gain_lower": 0.01, "gain_upper": 0.05}
    decision, reason = fitting.decision_of(rl, None, behavior, 0.95)
    assert decision == "deploy" and "+0.01" in reason and "same resampled episodes" in reason
    # a lower bound above the behaviour's value whose paired gain's interval reaches below 0: not evidence
    loose = {**row("cql/seed0", 0.9, 0.8), "gain": 0.12, "gain_lower": -0.01, "gain_upper": 0.2}
    assert fitting.decision_of(loose, None, behavior, 0.95)[0] == "behavior"
    # beating BC is asked of the paired gain over BC's estimate too
    bc = {**row("bc/seed0", 0.8, 0.75), "gain": 0.02, "gain_lower": 0.005, "gain_upper": 0.04}
    assert fitting.decision_of({**rl, "over_bc_lower": -0.002}, bc, behavior, 0.95)[0] == "bc"
    assert fitting.decision_of({**rl, "over_bc_lower": 0.002}, bc, behavior, 0.95)[0] == "deploy"
    # the test part's rows carry the one-sided bound (the 5 % quantile at 95 %), which decides:
    # above 0 where the two-sided interval's lower end (2.5 %) is not, and the reason says so
    close = {**rl, "gain_lower": -0.001, "gain_bound": 0.002}
    decision, reason = fitting.decision_of(close, None, behavior, 0.95)
    assert decision == "deploy" and "one-sided 95% lower bound +0.002" in reason
    assert fitting.decision_of({**close, "gain_bound": -0.0001}, None, behavior, 0.95)[0] == "behavior"
    assert fitting.decision_of({**close, "over_bc_lower": -0.003, "over_bc_bound": -0.001}, bc, behavior,
                               0.95)[0] == "bc"


def test_the_one_sided_bound_is_the_lower_quantile_of_the_paired_differences():
    from tether.ope.core import Estimate, paired_bound

    rng = np.random.default_rng(0)
    base = rng.normal(0.78, 0.01, 2000)
    est = base + rng.normal(0.02, 0.01, 2000)
    e = Estimate("model", float(est.mean()), None, None, samples=est)
    b = Estimate("observed", float(base.mean()), None, None, samples=base)
    d = est - base
    assert paired_bound(e, b, 0.95) == pytest.approx(np.quantile(d, 0.05))
    # looser than the two-sided interval's lower end at the same level
    assert paired_bound(e, b, 0.95) > np.quantile(d, 0.025)


def test_the_pessimistic_value_prices_what_the_selection_part_never_shows_at_the_worst():
    from tether.ope import model
    from tether.ope.core import TabularPolicy

    train = one_state([0] * 20 + [1] * 20, [0.5] * 20 + [1.0] * 20, "train")  # action 1 pays more here
    select = one_state([0] * 30, [0.0, 1.0] * 15, "select")  # ... and is never shown here
    bold, safe, half = (TabularPolicy(np.array([p])) for p in ([0.0, 1.0], [1.0, 0.0], [0.5, 0.5]))
    # filled from the training part's counts, the bold policy looks best on the selection part
    filled = model.estimate_many([bold, safe], select, bootstrap=20, fallback=train, unseen="worst")
    assert [e.value for e in filled] == [pytest.approx(1.0), pytest.approx(0.5)]
    # priced by the selection part alone, a pair it never shows ends at the worst return its rewards
    # allow (0), however often the policy goes there
    assert fitting.pessimistic_values([bold, safe, half], select, seed=0) == [
        pytest.approx(0.0), pytest.approx(0.5), pytest.approx(0.25)]


def test_a_spibb_finalist_is_the_most_pessimistic_value_of_the_tables_estimated_to_gain():
    def r(name, gain, lo95, pessimistic=None, kind="rl", usable=True):
        row = {"policy": name, "kind": kind, "usable": usable, "gain": gain, "gain_lower_95": lo95, "lower": 0.0}
        return row if pessimistic is None else {**row, "pessimistic": pessimistic}

    # as on ICU-Sepsis: a trained network (no pessimistic value: not a table) gains a little, the
    # aggressive table has the surest gain, the conservative table the best pessimistic value
    rows = [r("iql", 0.004, -0.03), r("n_wedge5", 0.092, 0.017, 0.29), r("n_wedge20", 0.029, -0.007, 0.48),
            r("n_wedge50", -0.01, -0.05, 0.60), r("unusable", 0.5, 0.4, 0.99, usable=False),
            r("bc", -0.03, -0.09, kind="bc")]
    assert rows[fitting.finalist(rows, "rl")]["policy"] == "n_wedge20"  # n_wedge50 does not gain
    assert rows[fitting.finalist(rows, "bc")]["policy"] == "bc"
    # no table gains: the surest gain of all, as where no count model decides
    losing = [{**row, "gain": -0.01} if "pessimistic" in row else row for row in rows]
    assert losing[fitting.finalist(losing, "rl")]["policy"] == "n_wedge5"
    plain = [{k: v for k, v in row.items() if k != "pessimistic"} for row in rows]
    assert plain[fitting.finalist(plain, "rl")]["policy"] == "n_wedge5"
    assert fitting.finalist([rows[4]], "rl") is None


def test_fit_decides_writes_its_evidence_and_resumes(tmp_path, capsys, known_coverage):
    ds = bandit(150)
    out = tmp_path / "fit"
    result = fitting.fit(ds, budget=TINY, out=out, progress=False, quiet=True)
    assert result.decision in fitting.DECISIONS
    saved = json.loads((out / "decision.json").read_text())
    assert saved["decision"] == result.decision and saved["reason"] == result.reason
    # the first calibrated method of fit's preference decides: wdr's few cases skip it
    assert saved["method"] == result.method == "model"
    assert saved["data_kind"] == result.data_kind  # its value: test_fit_without_a_calibrated_method_...
    assert saved["split"]["train"] + saved["split"]["select"] + saved["split"]["test"] == 150
    names = {r.get("candidate") for r in saved["candidates"]}
    assert names == {"bc", "cql-alpha0.1", "spibb-n_wedge10"}
    # one state: tabular data, so Π_b-SPIBB is planned in the training part's counts; both actions
    # were logged at least N∧ = 10 times there, so it may take action 1 outright: value 1 exactly
    (spibb,) = [r for r in saved["candidates"] if r.get("candidate") == "spibb-n_wedge10"]
    assert spibb["algo"] == "spibb" and spibb["options"] == {"n_wedge": 10} and spibb["kind"] == "rl"
    assert spibb["usable"] and spibb["value"] == pytest.approx(1.0) and spibb["lower"] == pytest.approx(1.0)
    # the count model decides, so the table has the pessimistic value a SPIBB finalist is chosen by
    estimated = [r for r in saved["candidates"] if "policy" in r]
    assert [r["candidate"] for r in estimated if "pessimistic" in r] == ["spibb-n_wedge10"]
    assert isinstance(spibb["pessimistic"], float) and spibb["gain"] > 0  # a gaining table: the finalist
    assert saved["chosen"]["policy"] == spibb["policy"]
    assert (out / "report.html").read_text().count(result.reason.split(":")[0]) >= 1
    assert "the one with the largest pessimistic value" in (out / "report.html").read_text()
    # SPIBB is planned, not trained: it has no run folder
    assert sorted(p.name for p in (out / "candidates").iterdir()) == ["bc", "cql-alpha0.1"]
    # on this bandit, valuing the data (CQL, SPIBB) finds the action cloning never picks; a table
    # estimated to gain is preferred to the trained run
    assert result.decision == "deploy", result.reason
    assert saved["chosen"]["candidate"] == "spibb-n_wedge10" and result.policy is not None
    obs = ds.observations[:10]
    assert np.all(result.policy.act(obs) == 1)
    from tether.export_loader import Policy

    exported = Policy(out / "policy.npz")
    assert np.array_equal(exported.act(obs), result.policy.act(obs))

    # a second fit into the same folder is refused; --resume reuses both candidates
    with pytest.raises(ConfigError, match="already holds files"):
        fitting.fit(ds, budget=TINY, out=out, progress=False, quiet=True)
    again = fitting.fit(ds, budget=TINY, out=out, resume=True, progress=False)
    assert capsys.readouterr().err.count("finished before, reused") == 2
    assert again.decision == result.decision and again.chosen == result.chosen
    # another seed's split is other data as far as this folder is concerned
    with pytest.raises(ConfigError, match="another seed"):
        fitting.fit(ds, budget=TINY, out=out, resume=True, seed=1, progress=False, quiet=True)


def test_with_no_table_a_trained_run_is_deployed_and_exported(tmp_path, known_coverage):
    ds = bandit(150)
    budget = dataclasses.replace(TINY, grid={**TINY.grid, "tabular": []})
    result = fitting.fit(ds, budget=budget, out=tmp_path / "fit", progress=False, quiet=True)
    assert result.decision == "deploy" and result.chosen["candidate"] == "cql-alpha0.1", result.reason
    assert result.chosen["run"] == str(Path("candidates") / "cql-alpha0.1")
    from tether.export_loader import Policy

    obs = ds.observations[:10]
    assert np.all(result.policy.act(obs) == 1)
    assert np.array_equal(Policy(tmp_path / "fit" / "policy.npz").act(obs), result.policy.act(obs))


def test_fit_without_a_calibrated_method_keeps_the_behaviour_and_says_why(tmp_path, monkeypatch):
    monkeypatch.setattr(calibration, "COVERAGE", {"tabular": {}, "features": {}, "continuous": {}})
    out = tmp_path / "fit"
    result = fitting.fit(bandit(150), budget=TINY, out=out, progress=False, quiet=True)
    saved = json.loads((out / "decision.json").read_text())
    assert saved["data_kind"] == result.data_kind == "tabular"
    assert result.decision == "behavior" and result.policy is None  # trained and reported, not decided on
    assert "no estimator's interval has been shown to hold its level on discrete actions and tabular" in result.reason
    assert any(w.startswith("no decision can rest on the estimates") for w in result.warnings)
    assert {r.get("candidate") for r in saved["candidates"]} == {"bc", "cql-alpha0.1", "spibb-n_wedge10"}


def test_spibb_dqn_is_a_candidate_on_discrete_data_that_is_not_tabular(tiny_discrete):
    standard = fitting.BUDGETS["standard"]
    features = [name for name, _ in fitting.trained_grid(tiny_discrete, standard, tabular=False)]
    tabular = [name for name, _ in fitting.trained_grid(tiny_discrete, standard, tabular=True)]
    assert features.count("spibb") == 3 and "spibb" not in tabular  # tabular data plans SPIBB from counts
    assert [o for a, o in fitting.trained_grid(tiny_discrete, standard, False) if a == "spibb"] == [
        {"min_prob": 0.05}, {"min_prob": 0.1}, {"min_prob": 0.2}]
    assert [o for _, o in standard.grid["tabular"]] == [{"n_wedge": 5}, {"n_wedge": 10}, {"n_wedge": 20}]


def test_selection_intervals_are_wider_for_more_candidates():
    assert fitting.selection_confidence(1, 0.95) == pytest.approx(0.95)
    assert fitting.selection_confidence(20, 0.95) == pytest.approx(0.9975)
    assert fitting.selection_confidence(500, 0.95) == 0.999  # the domain's most


def test_a_spibb_finalist_is_planned_again_on_the_training_and_selection_parts(tmp_path, known_coverage):
    ds = bandit(150)
    budget = fitting.Budget(steps=200, seeds=1, grid={"discrete": [("bc", {})], "tabular": [("spibb", {"n_wedge": 5})]},
                            fqe_steps=100, bootstrap=100, batch_size=32, hidden=(16, 16))
    result = fitting.fit(ds, budget=budget, out=tmp_path / "fit", progress=False, quiet=True)
    assert result.decision == "deploy" and result.chosen["candidate"] == "spibb-n_wedge5"
    assert result.chosen["planned_on"] == "train and select parts"
    assert "from the training and selection parts' counts" in result.chosen["planned"]
    # the exported table is the re-planned one: its counts are those of the two parts' episodes
    assert len(result.policy.states.states) == result.split["train"] + result.split["select"]
    (selected,) = [r for r in result.candidates if r.get("candidate") == "spibb-n_wedge5"]
    assert selected["gain_lower_95"] >= selected["gain_lower"]  # the chooser's level is the wider
