"""Each algorithm's update on small data: metrics present and finite, losses that fall, and
what the algorithm should learn where the answer is known."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tether import algos
from tether.algos.core import Batch, Spec
from tether.data import Dataset, Discrete
from tether.engine import train

SPEC = Spec(obs_dim=3, action_space=Discrete(4))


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
    state = algo.init(jax.random.PRNGKey(0), SPEC, cfg)
    batch = fixed_batch()
    update = jax.jit(lambda s: algo.step(s, batch, cfg, SPEC))
    losses = []
    for _ in range(200):
        state, m = update(state)
        assert all(np.isfinite(float(v)) for v in m.values())
        losses.append(float(m["loss"]))
    assert losses[-1] < 0.8 * losses[0]
    if name != "bc":
        assert {"q_data", "q_ood", "td_error"} <= set(m)
    actions = algo.greedy(state, batch.observations, cfg, SPEC)
    assert actions.shape == (64,) and int(actions.min()) >= 0 and int(actions.max()) < 4
    probs = algo.probabilities(state, batch.observations, cfg, SPEC)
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
    run = train(data, "bc", {"hidden": (32, 32)}, steps=1500, seeds=2, batch_size=256, chunk_size=500,
                progress=False)
    probs = run.action_probs(np.random.default_rng(1).normal(size=(500, 3)).astype(np.float32))
    freq = np.bincount(data.actions, minlength=4) / data.num_steps
    np.testing.assert_allclose(probs.mean(axis=1), np.broadcast_to(freq, (2, 4)), atol=0.04)


def test_dqn_learns_seen_rewards_and_invents_the_unseen_one():
    run = train(bandit(), "dqn", {"hidden": (32, 32), "learning_rate": 1e-3}, steps=2000, seeds=2,
                batch_size=256, chunk_size=500, progress=False)
    q = run.q_values(np.random.default_rng(1).normal(size=(200, 3)).astype(np.float32)).mean(axis=1)
    np.testing.assert_allclose(q[:, :3], np.broadcast_to([0.0, 1.0, 2.0], (2, 3)), atol=0.1)
    # action 3 is never logged: its value is whatever the network extrapolates, not its reward 3
    assert np.all(np.abs(q[:, 3] - 3.0) > 0.5)


def test_exact_pieces_of_the_losses():
    from tether.algos.bcq import allowed
    from tether.algos.cql import conservative_penalty
    from tether.algos.dqn import double_q_target
    from tether.algos.iql import expectile_loss

    # IQL Eq. 5: weight τ above the expectile, 1 − τ below
    np.testing.assert_allclose(expectile_loss(jnp.array([1.0, -1.0, 2.0]), 0.7), [0.7, 0.3, 2.8], rtol=1e-6)
    # CQL(H): log n on a flat Q, and it grows when an unlogged action's Q rises
    flat = conservative_penalty(jnp.zeros((3, 4)), jnp.array([0, 1, 2]))
    assert float(flat) == pytest.approx(np.log(4), rel=1e-6)
    raised = conservative_penalty(jnp.array([[0.0, 5.0, 0.0, 0.0]]), jnp.array([0]))
    assert float(raised) > float(flat)
    # BCQ: allowed where G(a|s) / max G > τ
    mask = allowed(jnp.log(jnp.array([[0.6, 0.3, 0.1]])), 0.3)
    assert mask.tolist() == [[True, True, False]]
    # double DQN: the online net picks the action, the target net prices it; terminals stop it
    target = double_q_target(jnp.array([[1.0, 2.0], [3.0, 0.0]]), jnp.array([[10.0, 20.0], [30.0, 40.0]]),
                             jnp.array([1.0, 1.0]), jnp.array([0.0, 1.0]), 0.5)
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
    cfg = algo.make_config({"hidden": (16, 16)})
    batch = fixed_batch()
    _, m = jax.jit(lambda s: algo.step(s, batch, cfg, SPEC))(algo.init(jax.random.PRNGKey(0), SPEC, cfg))
    assert 1.0 / 64 <= float(m["weight_ess"]) <= 1.0 and 0.0 <= float(m["weight_clipped"]) <= 1.0
