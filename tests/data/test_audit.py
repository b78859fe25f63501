"""`tether audit`: coverage numbers that can be checked by hand, and the warnings they raise."""

import json

import numpy as np
import pytest

from helpers import assert_one_line_error, run_cli
from tether.data import Dataset, Discrete
from tether.data.audit import audit, nearest, neighbour_action_shares


def test_nearest_matches_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(40_000, 3)).astype(np.float32)  # more than one distance block
    q = pts[[5, 17_000, 39_999]] + 0.01
    idx = nearest(q, pts, 7)
    brute = np.argsort(((q[:, None, :] - pts[None]) ** 2).sum(-1), axis=1)[:, :7]
    assert (idx == brute).all()


def _two_regions(n=400, rare_action=2):
    """States left of 0 always take action 0, right of 0 always action 1; action 2 once."""
    x = np.linspace(-1, 1, n, dtype=np.float32)[:, None]
    actions = (x[:, 0] > 0).astype(int)
    actions[n // 4] = rare_action
    term = np.zeros(n, bool)
    term[n // 2 - 1] = term[-1] = True
    return Dataset.from_transitions(x, actions, np.zeros(n, np.float32), np.roll(x, -1, 0), term,
                                    np.zeros(n, bool), Discrete(3), metadata={"gamma": 0.9})


def test_state_conditional_coverage_and_warnings():
    ds = _two_regions()
    shares = neighbour_action_shares(ds, np.array([0, 399]), k=10)
    np.testing.assert_allclose(shares, [[1, 0, 0], [0, 1, 0]])
    rep = audit(ds, k=10)
    assert rep["action_counts"] == [199, 200, 1] and rep["value_bound"] == [0.0, 0.0]
    # one action per state, except the ~20 states near the single a2 and near the border at 0
    assert 0.9 < rep["single_action_states"] < 1.0 and rep["supported_actions_per_state"] < 1.1
    assert rep["behavior_entropy"] < 0.05
    text = " ".join(rep["warnings"])
    assert "action 2 appears in 0.25% of steps" in text and "extrapolating" in text
    assert "essentially one action" in text and "every reward is 0" in text


def test_uniform_behaviour_has_no_coverage_warning():
    rng = np.random.default_rng(1)
    n = 3000
    x = rng.normal(size=(n, 2)).astype(np.float32)
    term = np.zeros(n, bool)
    term[99::100] = True
    ds = Dataset.from_transitions(x, rng.integers(0, 3, n), rng.normal(size=n).astype(np.float32),
                                  np.roll(x, -1, 0), term, np.zeros(n, bool), Discrete(3),
                                  behavior_probs=np.full(n, 1 / 3))
    rep = audit(ds)
    assert rep["warnings"] == []
    assert rep["behavior_entropy"] == pytest.approx(np.log(3), abs=0.1)
    assert rep["behavior_entropy_logged"] == pytest.approx(np.log(3), rel=1e-6)
    assert rep["supported_actions_per_state"] > 2.9


def test_continuous_audit(tiny_continuous):
    rep = audit(tiny_continuous, k=3)
    assert len(rep["local_action_std"]) == 2 and np.isfinite(rep["behavior_entropy"])
    assert rep["range_used"] == pytest.approx([1.0, 1.0])


def test_cli_audit_table_and_json(tmp_path):
    path = tmp_path / "d.npz"
    from tether.data.formats import save

    save(_two_regions(), path)
    out = tmp_path / "audit.json"
    proc = run_cli("audit", path, "--json", out, "--neighbours", "10")
    assert proc.returncode == 0, proc.stderr
    assert "warning: action 2 appears" in proc.stdout.replace("\n", " ")
    assert json.loads(out.read_text())["action_counts"] == [199, 200, 1]
    assert_one_line_error(run_cli("audit", tmp_path / "nope.npz"), "nope.npz")
