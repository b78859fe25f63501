"""`tether lesson --quick`, part 1: the JSON the lesson promises, with the lesson's exact numbers."""

import json

import pytest

from tether import lesson


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("lesson")
    res = lesson.run(out, quick=True, seeds=3, progress=False, parts=("two_state",))
    assert json.loads((out / "lesson.json").read_text()) == json.loads(json.dumps(res))
    return res["two_state"]


def test_exact_values(result):
    assert result["optimal"]["v_s1"] == pytest.approx(0.9, abs=1e-12)
    assert result["optimal"]["action_at_s2"] == "a1"
    assert result["behavior"]["v_s1"] == pytest.approx(0.72 / 0.82, abs=1e-12)
    assert result["dataset_counts"] == {"s1,a1": 100, "s1,a2": 29, "s2,a1": 100, "s2,a2": 0}
    assert result["naive_q"]["v_s1"] == pytest.approx(-9.0, abs=1e-12)
    assert result["naive_q"]["q_s2_a2"] == 5.0
    assert result["naive_q"]["action_at_s2"] == "a2"
    assert result["value_bound"] == pytest.approx(10.0)


def test_naive_dqn_per_seed_values_are_exact_for_its_greedy_policy(result):
    seeds = result["naive_dqn"]["seeds"]
    assert [d["seed"] for d in seeds] == [0, 1, 2]
    for d in seeds:
        # greedy a1 at s1 and s2 is worth 0.9 exactly; a2 at s2 from s1 is worth −9
        greedy_s1 = "a1" if d["q"][0][0] >= d["q"][0][1] else "a2"
        expected = {("a1", "a1"): 0.9, ("a1", "a2"): -9.0, ("a2", "a1"): 0.0, ("a2", "a2"): 0.0}
        assert d["v_s1"] == pytest.approx(expected[(greedy_s1, d["action_at_s2"])], abs=1e-9)
        assert d["q"][1][0] == pytest.approx(1.0, abs=0.05)  # the seen pair is learned
    assert result["naive_dqn"]["greedy_a2_at_s2"] == sum(d["action_at_s2"] == "a2" for d in seeds)


def test_bc_stays_close_to_the_behaviour(result):
    assert result["bc"]["v_s1"] == pytest.approx(result["behavior"]["v_s1"], abs=0.03)
    for b in result["bc"]["seeds"]:
        assert b["policy"][1][0] > 0.99  # a1 at s2, as the data always shows


def test_findings_report_what_happened(result):
    text = " ".join(result["findings"])
    assert "-9.000" in text and "0 times" in text
    flipped = result["naive_dqn"]["greedy_a2_at_s2"]
    if flipped:
        assert f"In {flipped} of 3 seeds the invented value beats Q(s2, a1)" in text
    if flipped < 3:
        assert f"In {3 - flipped} of 3 seeds the invented value stays below Q(s2, a1)" in text
