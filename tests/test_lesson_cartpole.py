"""`tether lesson --quick` end to end: part 2 on CartPole, its JSON, figures and summary.

Slow tier: the run trains five methods on three dataset sizes (about 3.5 minutes here), and what
it asserts is learning quality (naive DQN loses to BC, the fixes do not). The fast tier checks
part 1 exactly (tests/test_lesson.py)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def lesson_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("lesson")
    env = {**os.environ, "TETHER_DATA_DIR": str(tmp_path_factory.mktemp("datasets"))}
    proc = subprocess.run([sys.executable, "-m", "tether", "lesson", "--quick", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "CartPole-v1 on cartpole-narrow-v0" in proc.stdout
    return out


def test_json_has_every_method_per_seed(lesson_out):
    cp = json.loads((lesson_out / "lesson.json").read_text())["cartpole"]
    assert set(cp["methods"]) == {"dqn", "bc", "bcq", "cql", "iql"}
    for name, m in cp["methods"].items():
        assert len(m["returns"]) == 3, name
        if name != "bc":
            assert len(m["final_q_data"]) == 3 and len(m["final_q_ood"]) == 3
            assert len(m["curves"]["q_ood"][0]) == len(m["curves"]["step"])
    assert cp["value_bound"] == pytest.approx(100.0)
    assert len(cp["sizes"]) == 3 and cp["sizes"][0]["steps"] < cp["sizes"][-1]["steps"]
    assert cp["online_dqn"]["env_steps"] > 0 and len(cp["online_dqn"]["returns"]) == 3


def test_the_naive_policy_loses_to_bc_and_the_fixes_do_not(lesson_out):
    # fixed seeds on a fixed dataset: these are the lesson's claims as this run measured them
    m = json.loads((lesson_out / "lesson.json").read_text())["cartpole"]["methods"]
    assert m["dqn"]["return_mean"] < m["bc"]["return_mean"]
    assert np.mean(m["dqn"]["final_q_ood"]) > np.mean(m["dqn"]["final_q_data"])  # unseen looks better
    for name in ("cql", "iql"):
        assert m[name]["return_mean"] >= m["bc"]["return_mean"] - m["bc"]["return_std"] - 1e-9


def test_figures_and_markdown(lesson_out):
    md = (lesson_out / "lesson.md").read_text()
    for png in ("two_state_values.png", "cartpole_q.png", "cartpole_returns.png", "cartpole_online.png",
                "cartpole_sizes.png"):
        data = (lesson_out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, png
        assert f"({png})" in md
    assert "Part 2: CartPole-v1" in md and "Off-policy is not offline" in md


def test_the_lesson_is_also_a_report(lesson_out):
    html = (lesson_out / "lesson.html").read_text()
    assert html.count('src="data:image/png;base64,') >= 9  # its 5 figures and the runs' 4
    assert "Part 3: the evidence. Runs on cartpole-narrow-v0" in html and "Beats BC?" in html
    md = (lesson_out / "lesson.md").read_text()
    assert "divergence alarm" in md and "Beats BC?" in md
    m = json.loads((lesson_out / "lesson.json").read_text())["cartpole"]["methods"]
    for name in ("bcq", "cql", "iql"):  # the fixes never trip the alarm
        assert m[name]["alarm_steps"] == [None, None, None], name
    assert "alarm_steps" not in m["bc"]  # no Q-values: nothing to alarm on
    for name in m:
        assert (lesson_out / "cartpole" / name / "evaluation.json").is_file(), name
