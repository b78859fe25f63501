"""What every continuous algorithm does the same way: learn in unit actions on (optionally)
normalised observations, and report the same value metrics."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tether.algos.core import Batch, Metrics, Spec, to_unit

# Rows of each batch on which Q at random and at policy actions is measured, when it costs an
# extra forward pass: metrics are chunk means over ~1000 updates, so a random subset per update
# measures the same mean at a fraction of a batch's cost.
METRIC_ROWS = 64


def prepare(batch: Batch, spec: Spec) -> Batch:
    """The batch as the networks see it: normalised observations, actions in [−1, 1], rewards
    times the spec's reward_scale (1 unless the config normalises rewards)."""
    nxt = batch.next_actions
    return batch._replace(
        rewards=batch.rewards * spec.reward_scale,  # × 1.0 is exact: unscaled runs are unchanged
        observations=spec.normalize(batch.observations),
        next_observations=spec.normalize(batch.next_observations),
        actions=to_unit(batch.actions, spec.action_space),
        next_actions=None if nxt is None else to_unit(nxt, spec.action_space),
    )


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
