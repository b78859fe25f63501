"""The continuous suite: Pendulum and MuJoCo sets regenerated bit-identically from their names
with the committed SAC behaviour policies, checked against the registry, and normalized scores."""

import numpy as np
import pytest

import tether
from tether.data import Box
from tether.data.dataset import fingerprint
from tether.envs import suite
from tether.envs.continuous import CONTROL, LEVELS, ActorPolicy, load_layers, reference_returns

PENDULUM = [f"pendulum-{level}-v0" for level in LEVELS]
MUJOCO = [f"{key}-{level}-v0" for key in ("hopper", "halfcheetah", "walker2d") for level in LEVELS]
# Steps of the sets that check determinism, in whole episodes: at least two episodes in every set
# (three of Pendulum's 200 steps; two of Walker2d's expert) but HalfCheetah's random, medium and
# expert, whose one episode is 1 000 steps. 1 200 generated about twice the steps in all.
SMALL = 600


@pytest.fixture
def data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("TETHER_DATA_DIR", str(tmp_path / "datasets"))
    return tmp_path / "datasets"


def identical(a, b) -> bool:
    return fingerprint(a) == fingerprint(b) and a.metadata == b.metadata


def test_every_continuous_name_is_registered():
    for name in PENDULUM + MUJOCO:
        e = suite.get(name)
        assert e.level in LEVELS and e.env.env_id.split("-")[0].lower() == name.split("-")[0]
        assert len(e.digest) == 64, f"{name} has no recorded digest"
        assert e.steps > 0 and np.isfinite(e.return_mean)
        assert f"{e.env.env_id} {e.level}:" in e.description


@pytest.mark.parametrize("name", PENDULUM + [n for n in MUJOCO if not n.endswith("medium-replay-v0")])
def test_small_regeneration_is_bit_identical(name):
    a, b = suite.generate(name, steps=SMALL), suite.generate(name, steps=SMALL)
    assert identical(a, b)
    assert a.num_steps >= SMALL and isinstance(a.action_space, Box)
    assert a.metadata["env_id"] == suite.get(name).env.env_id and a.metadata["gamma"] == 0.99
    a.validate()


# the random and medium sets in the fast tier (the plain digest, and a trained actor's platform
# rule); the expert and medium-expert sets, which add nothing new to check, in the slow tier
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if "expert" in n else n
                                  for n in PENDULUM])
def test_pendulum_sets_match_the_registry(name, data_dir, caplog):
    ds = tether.load(name)
    e = suite.get(name)
    assert (ds.num_steps, ds.num_episodes) == (e.steps, e.episodes)
    if e.level in ("medium", "expert", "medium-expert") and not suite.on_actor_reference_platform():
        # the actor's float32 exp/tanh round otherwise without AVX-512: this platform's own
        # generation, said once, tagged, and taken from the cache as such
        assert "differs from the registry's digest" in caplog.text
        assert ds.metadata["generated_here"]["platform"] == suite.platform_tag()
        assert ds.episode_returns.mean() == pytest.approx(e.return_mean, rel=0.02)
        assert suite.is_cached(name) and fingerprint(tether.load(name)) == fingerprint(ds)
        return
    assert "differs" not in caplog.text  # the registry's digests, not this platform's own
    assert fingerprint(ds) == e.digest
    assert ds.episode_returns.mean() == pytest.approx(e.return_mean, abs=1e-6)
    assert suite.is_cached(name) and fingerprint(tether.load(name)) == e.digest  # from the cache


def test_levels_are_ordered_and_medium_is_about_a_third():
    for key, env in CONTROL.items():
        ret = {lv: suite.get(f"{key}-{lv}-v0").return_mean for lv in LEVELS}
        assert ret["random"] < ret["medium"] < ret["expert"], (key, ret)
        assert ret["medium"] < ret["medium-expert"] < ret["expert"], (key, ret)
        # the medium snapshot was chosen at 10 episodes; its 1M-step set lands near a third
        assert 10 < env.normalized_score(ret["medium"]) < 60, (key, ret)
        sel = env.selection()
        assert sel["medium"]["step"] < sel["expert"]["step"] <= sel["training"]["steps"]


def test_medium_replay_is_the_buffer_up_to_the_medium_snapshot():
    for key, env in CONTROL.items():
        ds = suite.generate(f"{key}-medium-replay-v0")
        sel = env.selection()
        # every step of the SAC run up to the snapshot, less the vector env's reset step after
        # each episode (the last one's may fall after the cut)
        upto = sel["medium"]["step"]
        assert ds.num_steps + ds.num_episodes - 1 <= upto <= ds.num_steps + ds.num_episodes, key
        assert np.all(np.abs(ds.actions) <= ds.action_space.high)
        ds.validate()


def test_reference_returns_are_what_the_policies_score():
    env = CONTROL["pendulum"]
    assert reference_returns("pendulum") == pytest.approx((env.random_return, env.expert_return), abs=1e-6)
    for env in CONTROL.values():
        assert suite.reference(env.env_id) == (env.random_return, env.expert_return)
        assert suite.normalized_score(env.env_id, [env.random_return, env.expert_return]) == (
            pytest.approx([0.0, 100.0]))
    assert suite.normalized_score("MountainCarContinuous-v0", [1.0]) is None


def test_numpy_actor_is_the_sac_actor():
    """The committed arrays run with NumPy give the JAX actor's mode exactly (to float32)."""
    import jax
    import jax.numpy as jnp

    from tether.algos.nets import TanhGaussianActor

    named, _ = load_layers(CONTROL["pendulum"].policies_file)
    layers = named["expert"]
    params = {"params": {"MLP_0": {f"Dense_{i}": {"kernel": jnp.asarray(w), "bias": jnp.asarray(b)}
                                   for i, (w, b) in enumerate(layers)}}}
    obs = np.random.default_rng(0).normal(size=(64, 3)).astype(np.float32)
    mean, log_std = jax.jit(TanhGaussianActor((256, 256), 1).apply)(params, obs)  # op by op: a second
    np_mean, np_log_std = ActorPolicy(layers, [-2.0], [2.0]).mean_log_std(obs)
    np.testing.assert_allclose(np_mean, mean, atol=1e-5)
    np.testing.assert_allclose(np_log_std, log_std, atol=1e-5)
