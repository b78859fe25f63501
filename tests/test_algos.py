"""Each algorithm's update on small data: metrics present and finite, losses that fall, and
what the algorithm should learn where the answer is known."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tether import algos
from tether.algos.core import Batch, Spec
from tether.data import Dataset, Discrete
from tether.engine import train

SPEC = Spec(obs_dim=3, action_space=Discrete(4))
UPDATES = 200


@partial(jax.jit, static_argnums=(0, 1))
def fit_fixed_batch(algo, cfg, key, batch):
    """A fresh state trained UPDATES updates on one batch, then asked for its actions there: one
    program per (algorithm, config), shared by the tests below. Step by step from Python, flax's
    init and apply ran op by op (each operation compiled anew) and 200 updates were 200 calls."""
    state = algo.init(key, SPEC, cfg)
    state, metrics = jax.lax.scan(lambda s, _: algo.step(s, batch, cfg, SPEC), state, None, length=UPDATES)
    obs = batch.observations
    return metrics, algo.greedy(state, obs, cfg, SPEC), algo.probabilities(state, obs, cfg, SPEC)


def fixed_batch(n=64, seed=0) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(
        observations=jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
        actions=jnp.asarray(rng.integers(0, 4, n), jnp.int32),
        rewards=jnp.asarray(rng.normal(size=n), jnp.float32),
        next_observations=jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
        terminals=jnp.asarray(rng.random(n) < 0.1, jnp.float32),
    )


@pytest.mark.parametrize("name", algos.names())
def test_update_metrics_finite_and_loss_falls_on_a_fixed_batch(name):
    algo = algos.get(name)
    cfg = algo.make_config({"hidden": (32, 32)})
    metrics, actions, probs = jax.device_get(fit_fixed_batch(algo, cfg, jax.random.PRNGKey(0), fixed_batch()))
    for key, values in metrics.items():  # every update's metrics, in order
        assert values.shape == (UPDATES,) and np.all(np.isfinite(values)), key
    losses = metrics["loss"]
    assert losses[-1] < 0.8 * losses[0]
    if name != "bc":
        assert {"q_data", "q_ood", "td_error"} <= set(metrics)
    assert actions.shape == (64,) and int(actions.min()) >= 0 and int(actions.max()) < 4
    np.testing.assert_allclose(np.asarray(probs).sum(-1), 1.0, rtol=1e-5)


def bandit(n=4000, probs=(0.6, 0.3, 0.1, 0.0), seed=0) -> Dataset:
    """One-step episodes from a state-independent behaviour policy; action a pays a."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    actions = rng.choice(4, size=n, p=probs)
    return Dataset.from_transitions(obs, actions, actions.astype(np.float32), np.zeros_like(obs),
                                    np.ones(n, bool), np.zeros(n, bool), Discrete(4), origin="bandit")


def test_bc_recovers_the_behaviour_action_frequencies():
    data = bandit()
    # batch 256 stays: at 32 the estimate's noise reaches the tolerance (0.043 at training seed 2);
    # the monitors are off, nothing here reads them
    run = train(data, "bc", {"hidden": (32, 32)}, steps=1500, seeds=2, batch_size=256, chunk_size=500,
                progress=False, diagnostics=False)
    probs = run.action_probs(np.random.default_rng(1).normal(size=(500, 3)).astype(np.float32))
    freq = np.bincount(data.actions, minlength=4) / data.num_steps
    np.testing.assert_allclose(probs.mean(axis=1), np.broadcast_to(freq, (2, 4)), atol=0.04)


def test_dqn_learns_seen_rewards_and_invents_the_unseen_one():
    # batch 32: the rewards are exact (action a pays a), so the smaller batch's noise stays far
    # inside the tolerances (deviations ≤ 0.02 and |Q(3) − 3| ≥ 2.1 over training seeds 0, 2, 4)
    run = train(bandit(), "dqn", {"hidden": (32, 32), "learning_rate": 1e-3}, steps=2000, seeds=2,
                batch_size=32, chunk_size=500, progress=False, diagnostics=False)
    q = run.q_values(np.random.default_rng(1).normal(size=(200, 3)).astype(np.float32)).mean(axis=1)
    np.testing.assert_allclose(q[:, :3], np.broadcast_to([0.0, 1.0, 2.0], (2, 3)), atol=0.1)
    # action 3 is never logged: its value is whatever the network extrapolates, not its reward 3
    assert np.all(np.abs(q[:, 3] - 3.0) > 0.5)


def test_exact_pieces_of_the_losses():
    from tether.algos.bcq import allowed
    from tether.algos.cql import conservative_penalty
    from tether.algos.dqn import double_q_target
    from tether.algos.iql import expectile_loss

    @jax.jit  # one program: op by op, each operation compiles anew
    def pieces():
        return (expectile_loss(jnp.array([1.0, -1.0, 2.0]), 0.7),
                conservative_penalty(jnp.zeros((3, 4)), jnp.array([0, 1, 2])),
                conservative_penalty(jnp.array([[0.0, 5.0, 0.0, 0.0]]), jnp.array([0])),
                allowed(jnp.log(jnp.array([[0.6, 0.3, 0.1]])), 0.3),
                double_q_target(jnp.array([[1.0, 2.0], [3.0, 0.0]]), jnp.array([[10.0, 20.0], [30.0, 40.0]]),
                                jnp.array([1.0, 1.0]), jnp.array([0.0, 1.0]), 0.5))

    expectile, flat, raised, mask, target = pieces()
    # IQL Eq. 5: weight τ above the expectile, 1 − τ below
    np.testing.assert_allclose(expectile, [0.7, 0.3, 2.8], rtol=1e-6)
    # CQL(H): log n on a flat Q, and it grows when an unlogged action's Q rises
    assert float(flat) == pytest.approx(np.log(4), rel=1e-6)
    assert float(raised) > float(flat)
    # BCQ: allowed where G(a|s) / max G > τ
    assert mask.tolist() == [[True, True, False]]
    # double DQN: the online net picks the action, the target net prices it; terminals stop it
    np.testing.assert_allclose(target, [1.0 + 0.5 * 20.0, 1.0])


def test_advantage_weights_report_how_many_rows_decide():
    from tether.algos.core import advantage_weights

    # equal advantages: every row counts (plain cloning)
    w, m = advantage_weights(jnp.zeros(8), 100.0)
    np.testing.assert_allclose(w, 1.0)
    assert float(m["weight_ess"]) == pytest.approx(1.0) and float(m["weight_clipped"]) == 0.0
    # one row far above the others: it alone decides, and it sits at the clip
    w, m = advantage_weights(jnp.array([10.0, -10.0, -10.0, -10.0]), 100.0)
    assert float(w[0]) == 100.0
    assert float(m["weight_ess"]) == pytest.approx(0.25, rel=1e-3)
    assert float(m["weight_clipped"]) == 0.25
    # two of four rows at equal weight, two near 0: half the batch
    _, m = advantage_weights(jnp.array([1.0, 1.0, -30.0, -30.0]), 100.0)
    assert float(m["weight_ess"]) == pytest.approx(0.5, rel=1e-6)


def test_iql_reports_its_weights():
    algo = algos.get("iql", "discrete")
    cfg = algo.make_config({"hidden": (32, 32)})  # the update test's program, already compiled
    m, _, _ = jax.device_get(fit_fixed_batch(algo, cfg, jax.random.PRNGKey(0), fixed_batch()))
    # every update's weights, the first one's from the fresh state included
    assert np.all(1.0 / 64 <= m["weight_ess"]) and np.all(m["weight_ess"] <= 1.0)
    assert np.all(0.0 <= m["weight_clipped"]) and np.all(m["weight_clipped"] <= 1.0)
