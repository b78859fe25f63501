"""Part 1 of the default lesson (what `make lesson` runs), 5 seeds: run with `make test-slow`."""

import pytest

from tether import lesson

pytestmark = pytest.mark.slow


def test_default_lesson(tmp_path):
    res = lesson.run(tmp_path, progress=False, parts=("two_state",))["two_state"]
    assert res["naive_q"]["v_s1"] == pytest.approx(-9.0, abs=1e-12)
    assert len(res["naive_dqn"]["seeds"]) == 5 and res["naive_dqn"]["steps"] == 10_000
    for d in res["naive_dqn"]["seeds"]:
        # the unseen pair gets a value the data never supports: far from its true −10
        assert d["q_s2_a2"] > -5.0
    for b in res["bc"]["seeds"]:
        assert b["v_s1"] == pytest.approx(res["behavior"]["v_s1"], abs=0.03)
