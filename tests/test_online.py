"""The online ε-greedy loop around the same update (the lesson's "off-policy is not offline")."""

import numpy as np
import pytest

from tether.errors import ConfigError
from tether.online import _epsilon, train_online


def test_online_dqn_runs_and_logs_returns():
    run = train_online("CartPole-v1", "dqn", {"hidden": (16, 16)}, steps=2000, seeds=2, chunk_size=250,
                       learning_starts=500, epsilon_decay_steps=1000, progress=False)
    assert run.step == 2000 and len(run.metrics) == 2 * 8
    early, late = run.metrics[0], run.metrics[-1]
    assert "q_data" not in early and "q_data" in late  # no updates before learning_starts
    assert early["episode_return"] is not None and early["episode_return"] > 0
    assert late["epsilon"] == pytest.approx(0.05)
    assert np.isfinite(late["q_data"]) and np.isfinite(late["q_ood"])
    assert run.act(np.zeros((3, 4), np.float32)).shape == (2, 3)
    again = train_online("CartPole-v1", "dqn", {"hidden": (16, 16)}, steps=2000, seeds=2, chunk_size=250,
                         learning_starts=500, epsilon_decay_steps=1000, progress=False)
    assert again.metrics == run.metrics  # seeded: the same run twice


def test_epsilon_schedule():
    assert _epsilon(0, 1.0, 0.05, 100) == 1.0
    assert _epsilon(50, 1.0, 0.05, 100) == pytest.approx(0.525)
    assert _epsilon(500, 1.0, 0.05, 100) == 0.05


def test_continuous_environment_is_refused():
    with pytest.raises(ConfigError, match="needs a discrete algorithm and environment"):
        train_online("Pendulum-v1", "dqn", steps=10, progress=False)
