"""What every continuous algorithm does the same way: actions off the data, the value metrics,
and a critic evaluated at several actions per state. The engine hands every update a prepared
batch (tether.algos.core.prepare): unit actions, normalised observations, scaled rewards."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tether.algos.core import Metrics

# Rows of each batch on which Q at random and at policy actions is measured, when it costs an
# extra forward pass: metrics are chunk means over ~1000 updates, so a random subset per update
# measures the same mean at a fraction of a batch's cost.
METRIC_ROWS = 64


def random_actions(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Uniform actions in [−1, 1]: actions away from the data, wherever the data lies."""
    return jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)


def value_metrics(q_data: jax.Array, q_random: jax.Array, q_policy: jax.Array, td: jax.Array) -> Metrics:
    """The metrics every value-based update returns. q_ood is the larger of the means at uniformly
    random actions and at the policy's actions: the more inflated of the two ways off the data."""
    q_random, q_policy = q_random.mean(), q_policy.mean()
    return {"q_data": q_data.mean(), "q_random": q_random, "q_policy": q_policy,
            "q_ood": jnp.maximum(q_random, q_policy), "td_error": jnp.abs(td).mean()}


def pairs(obs: jax.Array, actions: jax.Array) -> tuple[jax.Array, jax.Array]:
    """obs [B, d] broadcast against actions [..., B, a], for a critic on several actions per state."""
    return jnp.broadcast_to(obs, actions.shape[:-1] + obs.shape[-1:]), actions
