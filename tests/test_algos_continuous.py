"""The continuous-action algorithms: each update on tiny data, the pieces of the losses that have
an exact answer, the registry's names across action kinds, runs that keep their observation
statistics, and (slow) learning on a small Pendulum-v1 set."""

import dataclasses
import json
import re
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tether import algos
from tether.algos.core import Batch, Spec, from_unit, observation_stats, to_unit
from tether.algos.nets import (
    Critic,
    gaussian_log_prob,
    sample_tanh_gaussian,
    tanh_log_prob,
)
from tether.data import Box
from tether.engine import Run, train
from tether.errors import ConfigError

BOX = Box(low=(-1.0, -1.0), high=(1.0, 2.0))  # the tiny_continuous fixture's space
SPEC = Spec(obs_dim=3, action_space=BOX)
CONTINUOUS = algos.names("continuous")
VALUE_BASED = [n for n in CONTINUOUS if algos.get(n, "continuous").q_at is not None]


def fixed_batch(n=32, seed=0) -> Batch:
    rng = np.random.default_rng(seed)
    low, high = np.asarray(BOX.low), np.asarray(BOX.high)
    actions = rng.uniform(low, high, (n, 2))
    actions[:4] = [low, high, [low[0], high[1]], [high[0], low[1]]]  # logged actions on the bounds
    return Batch(
        observations=jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
        actions=jnp.asarray(actions, jnp.float32),
        rewards=jnp.asarray(rng.normal(size=n), jnp.float32),
        next_observations=jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
        terminals=jnp.asarray(rng.random(n) < 0.1, jnp.float32),
        next_actions=jnp.asarray(rng.uniform(low, high, (n, 2)), jnp.float32),
        has_next_action=jnp.asarray(rng.random(n) > 0.1, jnp.float32),
        mc_returns=jnp.asarray(rng.normal(size=n), jnp.float32),  # read by Cal-QL only
    )


def tiny_config(name: str, **extra) -> dict:
    cfg = {"hidden": (16, 16), **extra}
    cfg.update({"cql": {"num_samples": 3}, "calql": {"num_samples": 3}, "bcq": {"vae_hidden": (16, 16), "num_samples": 3},
                "sacn": {"num_critics": 3}, "edac": {"num_critics": 3}}.get(name, {}))
    return cfg


# The tests below run each algorithm's pieces as one compiled program per (algorithm, config):
# op by op, flax's init and apply compile every operation anew (seconds per algorithm, and none of
# it kept in the compilation cache), and 60 updates from Python are 60 calls.
UPDATES = 60


@partial(jax.jit, static_argnums=(0, 1))
def fit_fixed_batch(algo, cfg, key, batch, far):
    """A fresh state trained UPDATES updates on one batch: every update's metrics, the greedy
    actions at `far`, and (value-based algorithms) Q at the batch's own actions."""
    state = algo.init(key, SPEC, cfg)
    state, metrics = jax.lax.scan(lambda s, _: algo.step(s, batch, cfg, SPEC), state, None, length=UPDATES)
    q = algo.q(state, batch.observations, batch.actions, cfg, SPEC) if algo.q_at is not None else None
    return metrics, algo.greedy(state, far, cfg, SPEC), q


@partial(jax.jit, static_argnums=(0, 1))
def actor_outputs(algo, cfg, key, obs, sample_keys):
    """A fresh state's (loc, scale) and greedy actions at obs, and its online sampler's draws at
    obs[0], one per key (None where it has no sampler)."""
    state = algo.init(key, SPEC, cfg)
    loc, scale = algo.distribution(state, obs, cfg, SPEC)
    draws = (jax.vmap(lambda k: algo.sample(state, obs[:1], k, cfg, SPEC))(sample_keys)
             if algo.explores else None)
    return loc, scale, algo.greedy(state, obs, cfg, SPEC), draws


@pytest.mark.parametrize("name", CONTINUOUS)
def test_update_metrics_finite_and_actions_inside_the_bounds(name):
    algo = algos.get(name, "continuous")
    assert algo.action_kind == "continuous" and algo.name == name
    cfg = algo.make_config(tiny_config(name))
    batch = fixed_batch()
    far = jnp.concatenate([batch.observations, 1e3 * batch.observations])  # far outside the data
    ms, a, q = jax.device_get(fit_fixed_batch(algo, cfg, jax.random.PRNGKey(0), batch, far))
    for key, values in ms.items():  # every update's metrics, in order
        assert values.shape == (UPDATES,) and np.all(np.isfinite(values)), (key, values)
    m = {k: v[-1] for k, v in ms.items()}  # the last update's
    assert m["loss"] < ms["loss"][0]  # 60 steps on one batch: the fitted loss falls
    if name in VALUE_BASED:
        assert {"q_data", "q_ood", "q_random", "q_policy", "td_error"} <= set(m)
        np.testing.assert_array_equal(ms["q_ood"], np.maximum(ms["q_random"], ms["q_policy"]))  # every update's
        assert q.shape == (32,)
    if name in ("iql", "awac"):  # advantage-weighted actors say how many rows their weights keep
        assert 1.0 / 32 <= float(m["weight_ess"]) <= 1.0 and 0.0 <= float(m["weight_clipped"]) <= 1.0
    assert a.shape == (64, 2) and np.all(np.isfinite(a))
    assert np.all(a >= np.asarray(BOX.low)) and np.all(a <= np.asarray(BOX.high))


def test_bc_gaussian_switch_and_bad_policy_name():
    algo = algos.get("bc", "continuous")
    cfg = algo.make_config({"policy": "gaussian", "hidden": (16, 16)})
    state = jax.eval_shape(lambda k: algo.init(k, SPEC, cfg), jax.random.PRNGKey(0))  # the tree, not its values
    assert "log_std" in state.params["params"]  # the learned std of the Gaussian head
    with pytest.raises(ConfigError, match="deterministic, gaussian"):
        algo.make_config({"policy": "laplace"})


def test_unit_actions_round_trip_and_clip():
    a = jnp.asarray([[-1.0, -1.0], [1.0, 2.0], [0.0, 0.5]])
    u = to_unit(a, BOX)
    np.testing.assert_allclose(u, [[-1, -1], [1, 1], [0, 0]], atol=1e-6)
    np.testing.assert_allclose(from_unit(u, BOX), a, atol=1e-6)
    np.testing.assert_allclose(from_unit(jnp.asarray([[3.0, -3.0]]), BOX), [[1.0, -1.0]])


def test_log_probs_exact():
    mean, log_std = jnp.asarray([[0.3, -0.2]]), jnp.asarray([[-0.5, 0.1]])
    x = jnp.asarray([[0.1, 0.4]])
    std = np.exp(np.asarray(log_std))
    expected = np.sum(-0.5 * ((np.asarray(x) - np.asarray(mean)) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi)))
    np.testing.assert_allclose(jax.jit(gaussian_log_prob)(mean, log_std, x), [expected], rtol=1e-5)

    # the stable log-Jacobian of the sampler agrees with the density at the sampled action
    @jax.jit  # one program: op by op, each operation compiles anew
    def sampled(key, mean, log_std):
        a, logp = sample_tanh_gaussian(key, mean, log_std)
        return a, logp, tanh_log_prob(mean, log_std, a)

    a, logp, density = sampled(jax.random.PRNGKey(0), jnp.tile(mean, (500, 1)), jnp.tile(log_std, (500, 1)))
    assert np.all(np.abs(np.asarray(a)) < 1)
    np.testing.assert_allclose(logp, density, rtol=1e-3, atol=1e-3)


STOCHASTIC = {"iql": "clip", "awac": "clip", "bc": "clip", "sac": "tanh", "cql": "tanh", "calql": "tanh",
              "sacn": "tanh", "edac": "tanh"}


@pytest.mark.parametrize("name", CONTINUOUS)
def test_action_dist_is_the_actor_that_act_takes_the_mode_of(name):
    algo = algos.get(name, "continuous")
    if name not in STOCHASTIC:  # deterministic actors (td3, td3bc, rebrac, bcq) have no density
        assert algo.action_dist is None
        return
    assert algo.squash == STOCHASTIC[name]
    cfg = algo.make_config(tiny_config(name, **({"policy": "gaussian"} if name == "bc" else {})))
    obs = fixed_batch(8).observations
    keys = jax.random.split(jax.random.PRNGKey(2), 4000)
    loc, scale, greedy, sampled = actor_outputs(algo, cfg, jax.random.PRNGKey(1), obs, keys)
    assert loc.shape == scale.shape == (8, 2) and np.all(np.asarray(scale) > 0)
    mode = np.tanh(loc) if algo.squash == "tanh" else np.clip(loc, -1.0, 1.0)
    np.testing.assert_allclose(to_unit(greedy, BOX), mode, atol=1e-5)
    if algo.explores:  # the online sampler (SAC, IQL) draws from exactly this distribution
        draws = np.asarray(to_unit(sampled[:, 0], BOX))
        if algo.squash == "tanh":
            u = np.arctanh(np.clip(draws, -1 + 1e-6, 1 - 1e-6))
            np.testing.assert_allclose(u.mean(0), loc[0], atol=4 * float(scale[0].max()) / np.sqrt(4000))
            np.testing.assert_allclose(u.std(0), scale[0], rtol=0.06)
        else:  # clip(loc + scale·ε): against the same law drawn by NumPy
            law = np.clip(np.asarray(loc[0]) + np.asarray(scale[0]) * np.random.default_rng(0).normal(
                size=(200_000, 2)), -1.0, 1.0)
            np.testing.assert_allclose(draws.mean(0), law.mean(0), atol=4 * law.std(0).max() / np.sqrt(4000))
            np.testing.assert_allclose(draws.std(0), law.std(0), rtol=0.06)
            assert np.all(np.abs(draws) <= 1.0)
    if name == "bc":  # the deterministic choice has scale 0: no density to weigh by
        det = algo.make_config(tiny_config(name))
        _, zero, _, _ = actor_outputs(algo, det, jax.random.PRNGKey(1), obs, keys)
        assert np.all(np.asarray(zero) == 0)


def test_torch_init_draws_kernels_and_biases_within_one_over_root_fan_in():
    algo = algos.get("iql", "continuous")
    spec = Spec(obs_dim=17, action_space=Box(low=(-1.0,) * 6, high=(1.0,) * 6))
    cfg = algo.make_config({"weight_init": "torch"})
    params = jax.jit(lambda k: algo.init(k, spec, cfg))(jax.random.PRNGKey(0)).params  # op by op: seconds
    for net, fan_ins in (("v", (17, 256, 256)), ("pi", (17, 256, 256))):
        tree = params[net]["params"] if net == "v" else params[net]["params"]["MLP_0"]
        for i, fan_in in enumerate(fan_ins):
            for leaf in ("kernel", "bias"):
                w, bound = np.asarray(tree[f"Dense_{i}"][leaf]), fan_in**-0.5
                assert np.all(np.abs(w) <= bound) and np.all(w != 0), (net, i, leaf)
                if w.size >= 256:  # uniform on ±bound: its std is bound / √3
                    np.testing.assert_allclose(w.std(), bound / np.sqrt(3.0), rtol=0.2)
    with pytest.raises(ConfigError, match="iql option weight_init must be one of lecun, orthogonal, torch"):
        algo.make_config({"weight_init": "xavier"})


def test_orthogonal_init_is_orthonormal_and_runs_batched_under_jit():
    from tether.algos.nets import orthogonal

    # 11 → 256 is the shape whose LAPACK QR, batched over seeds inside jit, hung here
    shapes = [(11, 256), (256, 256), (256, 3)]
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    drawn = jax.jit(lambda keys: [jax.vmap(lambda k, shape=shape: orthogonal(2.0**0.5)(k, shape))(keys)
                                  for shape in shapes])(keys)  # each shape batched over the seeds, one program
    for shape, w in zip(shapes, drawn, strict=True):
        w = np.asarray(w)
        assert w.shape == (2, *shape)
        for m in w:
            gram = m.T @ m if shape[0] >= shape[1] else m @ m.T
            np.testing.assert_allclose(gram, 2.0 * np.eye(len(gram)), atol=1e-5)
        assert not np.allclose(w[0], w[1])  # each seed its own matrix
    # IQL with the authors' init trains on Hopper's shapes, two seeds at once
    algo = algos.get("iql", "continuous")
    cfg = algo.make_config({"weight_init": "orthogonal", "hidden": (256, 256)})
    spec = Spec(obs_dim=11, action_space=Box(low=(-1.0,) * 3, high=(1.0,) * 3))
    states = jax.jit(jax.vmap(lambda k: algo.init(k, spec, cfg)))(jax.random.split(jax.random.PRNGKey(0), 2))
    kernel = states.params["v"]["params"]["Dense_1"]["kernel"]
    np.testing.assert_allclose(kernel[0].T @ kernel[0], 2.0 * np.eye(256), atol=1e-4)


def test_critic_is_one_stacked_network():
    critic = Critic((8, 8), size=5)

    @jax.jit
    def init_and_apply(key):
        params = critic.init(key, jnp.zeros((1, 3)), jnp.zeros((1, 2)))
        return params, critic.apply(params, jnp.ones((4, 7, 3)), jnp.ones((4, 7, 2)))

    params, out = init_and_apply(jax.random.PRNGKey(0))
    kernels = [x.shape for x in jax.tree.leaves(params) if x.ndim == 3]
    assert kernels[0][0] == 5 and len(kernels) == 3  # every layer's kernel stacked on one axis
    assert out.shape == (5, 4, 7)  # extra leading axes (sampled actions per state) are kept
    assert float(jnp.std(out[:, 0, 0])) > 0  # the members are initialised apart


def test_td3bc_lambda_and_cql_penalty_exact():
    from tether.algos.continuous import cql, td3bc

    cfg = algos.get("td3bc", "continuous").make_config({})
    q = jnp.asarray([[2.0, -4.0], [9.0, 9.0]])  # critics × batch; λ uses the first critic
    pi = jnp.zeros((2, 2))
    b = fixed_batch(4)
    b = b._replace(observations=b.observations[:2], actions=jnp.asarray([[1.0, 0.0], [0.0, -1.0]]))
    loss, m = jax.jit(td3bc.actor_objective, static_argnums=3)(pi, q, b, cfg)
    np.testing.assert_allclose(float(m["lambda"]), 2.5 / 3.0, rtol=1e-6)
    np.testing.assert_allclose(float(loss), -(2.5 / 3.0) * -1.0 + 0.5, rtol=1e-6)

    # a critic that is the same constant everywhere: with importance sampling the logsumexp is the
    # constant plus log E[1/density], so the gap stays positive; without it, it is exactly 0
    ccfg = algos.get("cql", "continuous").make_config({"hidden": (4,), "num_samples": 4,
                                                       "importance_sample": False})
    params = jax.jit(lambda k: cql.init(k, SPEC, ccfg))(jax.random.PRNGKey(0)).params
    assert "log_alpha_prime" in params  # CQL's own scalar, beside SAC's parts
    params = {**params, "critic": jax.tree.map(jnp.zeros_like, params["critic"])}
    batch = fixed_batch(8)
    penalty = jax.jit(lambda p: cql.conservative_penalty(p, jnp.zeros((2, 8)), batch, ccfg, SPEC,
                                                         jax.random.PRNGKey(1)))(params)
    np.testing.assert_allclose([float(penalty.loss), float(penalty.metrics["cql_gap"])], [0.0, 0.0], atol=1e-5)


def test_calql_floors_the_policys_samples_at_the_monte_carlo_return():
    from tether.algos.continuous import calql, cql

    ccfg = algos.get("calql", "continuous").make_config({"hidden": (4,), "num_samples": 4,
                                                         "importance_sample": False})
    params = jax.jit(lambda k: calql.init(k, SPEC, ccfg))(jax.random.PRNGKey(0)).params
    params = {**params, "critic": jax.tree.map(jnp.zeros_like, params["critic"])}  # Q = 0 everywhere
    batch = fixed_batch(8)

    def both(returns):
        b = batch._replace(mc_returns=jnp.full(8, returns, jnp.float32))
        key = jax.random.PRNGKey(1)
        return (calql.calibrated_penalty(params, jnp.zeros((2, 8)), b, ccfg, SPEC, key),
                cql.conservative_penalty(params, jnp.zeros((2, 8)), b, ccfg, SPEC, key))

    below, plain = jax.jit(both)(-1.0)  # the floor under every Q: CQL's penalty exactly
    assert float(below.metrics["bound_rate"]) == 0.0 and "bound_rate" not in plain.metrics
    np.testing.assert_allclose(float(below.loss), float(plain.loss), atol=1e-6)
    above, _ = jax.jit(both)(2.0)  # 4 uniform samples at Q = 0 and 8 policy samples lifted to 2
    assert float(above.metrics["bound_rate"]) == 1.0
    gap = np.log((4 + 8 * np.exp(2.0)) / 12)  # logsumexp over the 12 less log 12, less Q at the data (0)
    np.testing.assert_allclose(float(above.metrics["cql_gap"]), gap, rtol=1e-5)
    np.testing.assert_allclose(float(above.loss), 5.0 * 2 * gap, rtol=1e-5)  # α = 5, two critics


def test_edac_diversity_of_identical_critics_is_exact():
    from tether.algos.continuous import edac, sac, sacn

    cfg = edac.EDACConfig(num_critics=4, hidden=(8,))
    params = jax.jit(lambda k: sac.init(k, SPEC, cfg))(jax.random.PRNGKey(0)).params
    clones = jax.tree.map(lambda x: jnp.broadcast_to(x[:1], x.shape), params["critic"])
    batch = fixed_batch(8)

    def penalty(critic):
        return sacn.diversity_penalty({**params, "critic": critic}, None, batch, cfg, SPEC, None)

    # identical critics: every pair's gradients point the same way, cos = 1 for N(N−1) pairs
    same = jax.jit(penalty)(clones)
    np.testing.assert_allclose([float(same.metrics["grad_similarity"]), float(same.loss)], [4.0, 4.0], rtol=1e-5)
    assert float(jax.jit(penalty)(params["critic"]).metrics["grad_similarity"]) < 4.0 - 1e-3


def test_rebrac_penalties_exact():
    from tether.algos.continuous import rebrac, td3

    cfg = algos.get("rebrac", "continuous").make_config({"hidden": (8, 8)})
    q = jnp.asarray([[2.0, -4.0], [9.0, 9.0]])  # critics × batch; ReBRAC's λ and Q use their min
    b = fixed_batch(4)._replace(actions=jnp.asarray([[1.0, 0.0], [0.0, -1.0]]))
    loss, m = jax.jit(rebrac.actor_objective, static_argnums=3)(jnp.zeros((2, 2)), q, b, cfg)
    np.testing.assert_allclose(float(m["lambda"]), 1.0 / 3.0, rtol=1e-6)
    np.testing.assert_allclose(float(loss), 1.0 - (1.0 / 3.0) * -1.0, rtol=1e-6)  # ‖·‖² summed: 1 per row

    # the critic's penalty moves the target by −γ (1 − d) β₂ ‖ã' − a'‖², only where a' was logged
    batch = fixed_batch(32)
    key = jax.random.PRNGKey(3)

    @jax.jit  # one program: op by op, each operation compiles anew
    def targets(init_key, batch, key):
        state = td3.init(init_key, SPEC, cfg)
        free, _ = rebrac.penalised_target(state, batch, dataclasses.replace(cfg, critic_bc_coef=0.0), SPEC, key)
        pen, pm = rebrac.penalised_target(state, batch, dataclasses.replace(cfg, critic_bc_coef=2.0), SPEC, key)
        return state, free, pen, pm, td3.smoothed_action(state, batch, cfg, SPEC, key)

    state, free, pen, pm, a_next = targets(jax.random.PRNGKey(0), batch, key)
    dist = np.sum((np.asarray(a_next) - np.asarray(batch.next_actions)) ** 2, -1)
    live = np.asarray(batch.has_next_action) * (1.0 - np.asarray(batch.terminals))
    assert 0 < live.sum() < 32
    np.testing.assert_allclose(np.asarray(pen) - np.asarray(free), -0.99 * 2.0 * live * dist, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(float(pm["critic_bc"]), np.mean(np.asarray(batch.has_next_action) * dist), rtol=1e-5)

    # LayerNorm in the critics only; three hidden layers each by default
    default = algos.get("rebrac", "continuous").make_config({})
    full = jax.eval_shape(lambda k: td3.init(k, SPEC, default), jax.random.PRNGKey(0))  # the tree, not its values
    critic_layers = full.critic["params"]["Ensemble_0"]["VmapMLP_0"]
    assert sorted(critic_layers) == ["Dense_0", "Dense_1", "Dense_2", "Dense_3", "LayerNorm_0", "LayerNorm_1", "LayerNorm_2"]
    assert sorted(full.actor["params"]["MLP_0"]) == ["Dense_0", "Dense_1", "Dense_2", "Dense_3"]

    # a source without next actions (the online replay) is refused by name, not trained on wrongly
    bare = Batch(*batch[:5])
    with pytest.raises(ConfigError, match="rebrac needs the dataset's next actions"):
        algos.get("rebrac", "continuous").step(state, bare, cfg, SPEC)


def test_iql_reward_normalisation_is_a_change_of_units(tiny_continuous, tmp_path):
    """IQL's r · 1000 / (max − min return): training with the scale on rewards r equals training
    without it on rewards r · scale, and the values it reports and answers come back in r's units."""
    from tether.algos.core import reward_scale

    iql = algos.get("iql", "continuous")
    cfg = iql.make_config({"hidden": (8, 8)})
    assert cfg.normalize_rewards  # the paper's locomotion setting is the default
    scaled_spec = dataclasses.replace(SPEC, reward_scale=4.0)
    batch = fixed_batch(32)
    obs, act = batch.observations[:5], batch.actions[:5]

    @jax.jit  # one program (op by op it takes 20 times as long); each update its own computation
    def both(key, batch):
        state = iql.init(key, SPEC, cfg)
        by_spec, m_spec = iql.step(state, batch, cfg, scaled_spec)
        by_hand, m_hand = iql.step(state, batch._replace(rewards=batch.rewards * 4.0), cfg, SPEC)
        return (by_spec, m_spec, iql.q(by_spec, obs, act, cfg, scaled_spec),
                by_hand, m_hand, iql.q(by_hand, obs, act, cfg, SPEC))

    by_spec, m_spec, q_spec, by_hand, m_hand, q_hand = both(jax.random.PRNGKey(0), batch)
    for a, b in zip(jax.tree.leaves(by_spec.params), jax.tree.leaves(by_hand.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    for key in ("q_data", "q_random", "q_policy", "td_error", "v", "advantage"):
        np.testing.assert_allclose(4.0 * float(m_spec[key]), float(m_hand[key]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(4.0 * np.asarray(q_spec), np.asarray(q_hand), rtol=1e-5)

    # the engine sets the factor from the episodes' returns (0.75 and 2.0 here) and keeps it in the run
    assert reward_scale(tiny_continuous) == pytest.approx(1000.0 / 1.25)
    run = train(tiny_continuous, "iql", {"hidden": (8, 8)}, steps=4, seeds=1, batch_size=4, chunk_size=2,
                out=tmp_path / "run", progress=False, diagnostics=False)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["spec"]
    assert saved["reward_scale"] == pytest.approx(800.0)
    assert Run.load(tmp_path / "run").spec.reward_scale == pytest.approx(800.0)
    off = train(tiny_continuous, "iql", {"hidden": (8, 8), "normalize_rewards": False}, steps=4, seeds=1,
                batch_size=4, chunk_size=2, progress=False, diagnostics=False)
    assert off.spec.reward_scale == 1.0 and run.spec.reward_scale == pytest.approx(800.0)

    # one return for every episode: no range to scale by, said in one line
    flat = tiny_continuous.__class__.from_transitions(
        tiny_continuous.observations, tiny_continuous.actions, np.zeros(5, np.float32),
        tiny_continuous.next_observations, tiny_continuous.terminals, tiny_continuous.timeouts,
        tiny_continuous.action_space, origin="flat.npz")
    with pytest.raises(ConfigError, match="every episode of flat.npz has the same return"):
        train(flat, "iql", {"hidden": (8, 8)}, steps=2, seeds=1, batch_size=4, chunk_size=2, progress=False)


def test_next_actions_are_the_next_row_of_the_episode(tiny_continuous):
    from tether.engine import DeviceData

    batch = DeviceData.from_dataset(tiny_continuous).sample(jax.random.PRNGKey(0), 400)
    acts = tiny_continuous.actions
    rows = [int(np.flatnonzero((acts == a).all(1))[0]) for a in np.asarray(batch.actions)]
    assert set(rows) == set(range(5))
    # rows 0-2 are an episode ending in a terminal, rows 3-4 one cut by a timeout: rows 2 and 4
    # have no logged next action (row 3's action is the next episode's, not row 2's)
    has = np.asarray(batch.has_next_action)
    nxt = np.asarray(batch.next_actions)
    for r, h, a in zip(rows, has, nxt, strict=True):
        assert h == (r not in (2, 4)), r
        if h:
            np.testing.assert_array_equal(a, acts[r + 1])


def test_rebrac_trains_on_a_small_pendulum_set():
    from tether.envs.collect import rollouts

    data = rollouts("Pendulum-v1", pendulum_controller(1.0), episodes=2, seed=0)
    run = train(data, "rebrac", {"hidden": (16, 16)}, steps=40, chunk_size=20, batch_size=64,
                progress=False, diagnostics=False)  # the keys below are the update's own
    for line in run.metrics:
        for key in ("loss", "critic_loss", "actor_loss", "actor_bc", "critic_bc", "lambda",
                    "q_data", "q_random", "q_policy", "q_ood", "td_error"):
            assert np.isfinite(line[key]), key
        assert line["critic_bc"] > 0  # every sampled row but the episodes' last has a logged a'
    assert run.act(data.observations[:5]).shape == (1, 5, 1)


# ---------------------------------------------------------------- names across action kinds


def test_paper_names_mean_both_kinds():
    for name in ("bc", "cql", "iql"):
        assert algos.kinds(name) == ["discrete", "continuous"]
        assert algos.get(name, "discrete").action_kind == "discrete"
        assert algos.get(name, "continuous").action_kind == "continuous"
        assert algos.get(name).action_kind == "discrete"  # run folders from before continuous
    assert algos.kinds("dqn") == ["discrete"] and algos.kinds("td3bc") == ["continuous"]
    assert algos.get("td3bc").action_kind == "continuous"  # a name's only kind needs no kind
    assert "td3bc" in algos.names(None) and "td3bc" not in algos.names()
    with pytest.raises(ConfigError, match=r"unknown algorithm 'nope'; known: bc, .*spibb \(discrete\); awac, .*td3bc \(continuous\)$"):
        algos.kinds("nope")


def test_cli_lists_both_kinds():
    from click.testing import CliRunner

    from tether.cli import cli

    result = CliRunner().invoke(cli, ["algos"])
    assert result.exit_code == 0
    rows = [line.split()[:2] for line in result.output.splitlines()]
    rows = [r for r in rows if len(r) == 2 and r[1] in algos.KINDS]  # summaries may wrap
    assert ["iql", "discrete"] in rows and ["iql", "continuous"] in rows and ["td3bc", "continuous"] in rows
    assert ["rebrac", "continuous"] in rows
    assert len(rows) == len(algos.names("discrete")) + len(algos.names("continuous"))


def test_kind_mismatch_is_one_line_naming_both(tiny_continuous, tiny_discrete):
    with pytest.raises(ConfigError) as e:
        train(tiny_continuous, "dqn", steps=1, progress=False)
    assert str(e.value) == ("algorithm dqn takes discrete actions but dataset tiny.npz has "
                            "continuous actions")
    with pytest.raises(ConfigError) as e:
        train(tiny_discrete, "td3bc", steps=1, progress=False)
    assert str(e.value) == ("algorithm td3bc takes continuous actions but dataset tiny.parquet has "
                            "discrete actions")
    with pytest.raises(ConfigError, match="takes continuous actions, not discrete"):
        algos.get("td3", "discrete")


def test_run_keeps_kind_and_observation_statistics(tiny_continuous, tmp_path):
    run = train(tiny_continuous, "td3bc", {"hidden": (16, 16)}, steps=10, chunk_size=10,
                out=tmp_path / "r", progress=False)
    saved = json.loads((tmp_path / "r" / "config.json").read_text())
    assert saved["algo"] == "td3bc" and saved["action_kind"] == "continuous"
    mean, std = observation_stats(tiny_continuous.observations)
    np.testing.assert_allclose(saved["spec"]["obs_mean"], mean)
    np.testing.assert_allclose(saved["spec"]["obs_std"], std)
    np.testing.assert_allclose(std, tiny_continuous.observations.std(0) + 1e-3, rtol=1e-5)
    loaded = Run.load(tmp_path / "r")
    assert loaded.spec == run.spec and loaded.algo is run.algo
    obs = tiny_continuous.observations
    np.testing.assert_array_equal(loaded.act(obs), run.act(obs))
    # the statistics are applied in act: the same parameters without them act differently
    bare = Run(run.algo, run.config, Spec(3, BOX), run.settings, run.state, run.step)
    assert not np.allclose(bare.act(obs), run.act(obs))
    # continuous diagnostics: Q at logged vs random and policy actions against the value bound
    line = run.metrics[-1]
    for key in ("q_above_bound", "q_below_bound", "ood_gap", "probe_q_data", "probe_q_ood",
                "overestimation", "policy_distance", "q_data", "q_ood", "td_error"):
        assert np.isfinite(line[key]), key
    assert line["probe_q_ood"] - line["probe_q_data"] == pytest.approx(line["ood_gap"], abs=1e-5)


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_every_default_config_survives_the_run_folders_json(kind):
    """Run.load rebuilds the config from config.json's algo_config: every option, None included
    (SAC's target_entropy), comes back as it was written."""
    for name in algos.names(kind):
        algo = algos.get(name, kind)
        cfg = algo.config()
        saved = json.loads(json.dumps(dataclasses.asdict(cfg)))
        assert algo.make_config(saved) == cfg, name
    sac = algos.get("sac", "continuous")
    assert sac.make_config({"target_entropy": "-2.5"}).target_entropy == -2.5
    with pytest.raises(ConfigError, match=re.escape("sac option target_entropy must be a finite number, or none, got 'high'")):
        sac.make_config({"target_entropy": "high"})


def test_same_name_loads_the_kind_it_was_trained_with(tiny_continuous, tmp_path):
    train(tiny_continuous, "bc", {"hidden": (8,)}, steps=4, chunk_size=4, out=tmp_path / "bc",
          progress=False, diagnostics=False)
    loaded = Run.load(tmp_path / "bc")
    assert loaded.algo.action_kind == "continuous" and loaded.algo.name == "bc"
    assert loaded.act(tiny_continuous.observations).shape == (1, 5, 2)


# ---------------------------------------------------------------- learning (slow)


def pendulum_controller(noise: float):
    """Energy pumping until near upright, then PD: about −130 per episode without noise."""

    def policy(obs, rng):
        c, s, w = obs
        if c > 0.85:
            u = -(10.0 * np.arctan2(s, c) + 2.0 * w)
        else:
            energy = 0.5 * w**2 + 15.0 * (c - 1.0)  # 0 at rest upright (θ̈ = 15 sin θ + 3u)
            u = 2.0 * np.sign(w) if energy < 0 else -0.5 * np.sign(w)
        return np.array([np.clip(u + noise * rng.normal(), -2.0, 2.0)], np.float32), None

    return policy


def pendulum_noisy():
    """40 episodes (8 000 steps) of the controller with Gaussian action noise of σ = 1 N·m."""
    from tether.envs.collect import rollouts

    return rollouts("Pendulum-v1", pendulum_controller(1.0), episodes=40, seed=0)


@pytest.mark.slow
def test_td3bc_and_iql_beat_random_on_pendulum():
    from tether.envs.collect import rollouts
    from tether.rollouts import evaluate

    data = pendulum_noisy()
    noisy_return = data.episode_returns.mean()
    random_return = rollouts("Pendulum-v1", None, episodes=10, seed=100).episode_returns.mean()
    assert random_return < -1000 and noisy_return > -300
    returns = {}
    # IQL's actor needs a settled advantage: at 4 000 updates its weights are still mostly critic
    # error and it scored −1400 here, below random (LeCun init); at 20 000 with the authors'
    # orthogonal init, −481 and −335
    for name, steps in (("td3bc", 4000), ("bc", 4000), ("iql", 20_000)):
        run = train(data, name, {"hidden": (64, 64)}, steps=steps, seeds=2, chunk_size=1000,
                    progress=False)
        returns[name] = evaluate(run, "Pendulum-v1", episodes=5, seed=10).mean
    print({k: v.round(1).tolist() for k, v in returns.items()}, noisy_return, random_return)
    assert np.all(returns["td3bc"] > random_return + 800), returns["td3bc"]
    assert np.all(returns["td3bc"] > returns["bc"].min() - 100), returns  # on a par with BC here
    assert np.all(returns["iql"] > random_return + 300), returns["iql"]


@pytest.mark.slow
def test_td3bc_rebrac_and_iql_beat_bc_on_pendulum_medium_expert():
    """The suite's mixed Pendulum set: half a 2 000-step SAC policy (−959), half the expert (−155),
    behaviour −557. Deterministic BC averages the two policies' actions and lands near the medium
    one; the Q term lets TD3+BC and ReBRAC prefer the expert's actions. TD3+BC's α is 10 here, not
    the paper's 2.5: at 2.5 its λ·Q term is too weak at Pendulum's value scale (−850 and −876 at
    20 000 updates, both seeds). IQL needs longer: its advantage weights are mostly the critics'
    lag while V is still falling (V −49 at 5 000 updates, −96 at 20 000), so it trains 30 000
    updates, where it beat BC on both seeds (−434 and −776) and the behaviour on one."""
    import tether
    from tether.rollouts import evaluate

    data = tether.load("pendulum-medium-expert-v0")
    behaviour = data.episode_returns.mean()
    assert -600 < behaviour < -500
    returns = {}
    for name, extra, steps in (("td3bc", {"alpha": 10.0}, 10_000), ("rebrac", {}, 10_000), ("bc", {}, 10_000),
                               ("iql", {}, 30_000)):
        run = train(data, name, {"hidden": (256, 256), **extra}, steps=steps, seeds=2, chunk_size=1000,
                    progress=False)
        returns[name] = evaluate(run, "Pendulum-v1", episodes=10, seed=10).mean
    print({k: v.round(1).tolist() for k, v in returns.items()}, behaviour)
    for name in ("td3bc", "rebrac"):
        assert np.all(returns[name] > behaviour), (name, returns)
        assert returns[name].mean() > returns["bc"].mean(), (name, returns)
    assert np.all(returns["iql"] > returns["bc"].max()), returns  # both seeds above BC's better seed
