"""Learning-quality claims of the discrete algorithms, 5 fixed seeds each: `make test-slow`."""

import numpy as np
import pytest

from tether.data.registry import load_any
from tether.engine import train
from tether.lesson import CARTPOLE_CONFIG
from tether.rollouts import evaluate

pytestmark = pytest.mark.slow
SEEDS = 5


def returns(data, algo, steps):
    run = train(data, algo, CARTPOLE_CONFIG, steps=steps, seeds=SEEDS, chunk_size=1000, progress=False)
    return run, evaluate(run, "CartPole-v1", episodes=5, seed=1_000_000).mean


def test_naive_dqn_fails_on_the_low_coverage_set():
    data = load_any("cartpole-narrow-v0")
    bound = float(data.rewards.max()) / (1 - 0.99)
    run, dqn = returns(data, "dqn", 25_000)
    _, bc = returns(data, "bc", 5_000)
    q_ood = np.array([[m["q_ood"] for m in run.metrics if m["seed"] == s][-1] for s in run.seeds])
    failed = (q_ood > bound) | (dqn < bc.mean())
    assert failed.sum() >= 4, (q_ood, dqn, bc)


def test_cql_and_iql_hold_up_against_bc_on_the_mixed_set():
    data = load_any("cartpole-mixed-v0")
    _, bc = returns(data, "bc", 10_000)
    for algo in ("cql", "iql"):
        _, r = returns(data, algo, 10_000)
        assert r.mean() >= bc.mean() - bc.std(), (algo, r, bc)
