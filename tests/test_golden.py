"""Behaviour pinned across refactors: every algorithm's losses over 100 updates and its outputs
(act, probabilities, Q, action distributions) on one small fixed run equal what
tools/record_golden.py recorded in tests/golden/runs.json, to 1e-5."""

import json
from pathlib import Path

import numpy as np
import pytest

from helpers import load_script

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = json.loads((ROOT / "tests" / "golden" / "runs.json").read_text())
TOL = 1e-5


@pytest.fixture(scope="module")
def now():
    return load_script(ROOT / "tools" / "record_golden.py").record()


def close(a, b) -> bool:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= TOL * np.maximum(1.0, np.abs(b))))


@pytest.mark.parametrize("key", sorted(GOLDEN))
def test_same_losses_and_outputs_as_recorded(now, key):
    assert key in now, f"{key} is recorded but no longer runs"
    want, got = GOLDEN[key], now[key]
    assert [m["step"] for m in got["metrics"]] == [m["step"] for m in want["metrics"]]
    for w, g in zip(want["metrics"], got["metrics"], strict=True):
        assert set(g) == set(w), (key, sorted(set(g) ^ set(w)))
        for name in w:
            assert close(g[name], w[name]), (key, w["step"], w["seed"], name, g[name], w[name])
    assert set(got["outputs"]) == set(want["outputs"]), key
    for name, value in want["outputs"].items():
        assert close(got["outputs"][name], value), (key, name)


def test_every_algorithm_is_recorded(now):
    assert sorted(now) == sorted(GOLDEN)
