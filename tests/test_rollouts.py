"""Rollouts in real gymnasium environments."""

import numpy as np
import pytest

from tether.engine import train
from tether.envs.collect import rollouts
from tether.errors import ConfigError
from tether.rollouts import evaluate


@pytest.fixture(scope="module")
def cartpole_run():
    data = rollouts("CartPole-v1", episodes=20, seed=0)
    return train(data, "bc", {"hidden": (16,)}, steps=50, seeds=2, chunk_size=50, batch_size=64,
                 progress=False)


def test_returns_per_seed_and_episode(cartpole_run):
    ev = evaluate(cartpole_run, "CartPole-v1", episodes=3, seed=0)
    assert ev.returns.shape == (2, 3)
    assert np.all(ev.returns >= 1) and np.all(ev.returns <= 500)
    again = evaluate(cartpole_run, "CartPole-v1", episodes=3, seed=0)
    assert np.array_equal(ev.returns, again.returns)
    d = ev.to_dict()
    assert [s["seed"] for s in d["seeds"]] == [0, 1] and len(d["seeds"][0]["returns"]) == 3


def test_a_scripted_good_policy_scores_higher_than_random():
    # the engine's BC on a good scripted controller's data must beat uniform random actions
    def push_with_pole(obs, rng):
        return int(obs[2] + 0.5 * obs[3] > 0), 1.0

    good = rollouts("CartPole-v1", push_with_pole, episodes=10, seed=0)
    run = train(good, "bc", {"hidden": (32,)}, steps=500, seeds=1, chunk_size=500, batch_size=128,
                progress=False)
    random_return = rollouts("CartPole-v1", episodes=10, seed=100).episode_returns.mean()
    assert evaluate(run, "CartPole-v1", episodes=5).mean[0] > 3 * random_return


def test_mismatched_environment_is_refused(cartpole_run):
    with pytest.raises(ConfigError, match="expects observations of 4 values"):
        evaluate(cartpole_run, "Acrobot-v1", episodes=1)
    with pytest.raises(ConfigError, match="cannot make environment 'NoSuchEnv-v0'"):
        evaluate(cartpole_run, "NoSuchEnv-v0", episodes=1)
