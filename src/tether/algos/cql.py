"""Discrete conservative Q-learning: double DQN plus a penalty that pushes Q down on every action
(a soft maximum) and back up on the logged one, so unseen actions cannot look better than seen."""

from __future__ import annotations

from dataclasses import dataclass

import jax

from tether.algos import dqn
from tether.algos.core import Algorithm, Batch, Metrics, Spec, take


@dataclass(frozen=True)
class CQLConfig:  # Kumar et al. 2020, "Conservative Q-Learning for Offline RL", Eq. 4 (CQL(H))
    alpha: float = 1.0  # α: weight of the conservative penalty
    gamma: float = 0.99
    learning_rate: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)
    target_update_period: int = 1000  # as the double DQN it is built on
    huber_delta: float = 1.0


init = dqn.init


def conservative_penalty(q: jax.Array, actions: jax.Array) -> jax.Array:
    """E_s[log Σ_a exp Q(s, a) − Q(s, a_data)]: the CQL(H) regulariser for discrete actions."""
    return (jax.nn.logsumexp(q, axis=-1) - take(q, actions)).mean()


def update(state: dqn.DQNState, batch: Batch, cfg: CQLConfig, spec: Spec) -> tuple[dqn.DQNState, Metrics]:
    net = dqn.q_net(spec, cfg)
    target = dqn.next_state_target(net, state, batch, cfg.gamma)

    def loss_fn(params):
        td_loss, (q, q_data, td) = dqn.td_loss(net, params, batch, target, cfg)
        penalty = conservative_penalty(q, batch.actions)
        return td_loss + cfg.alpha * penalty, {"td_loss": td_loss, "cql_penalty": penalty,
                                               **dqn.q_metrics(q, q_data, td, batch.actions)}

    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    metrics = {"loss": loss, **metrics}
    return dqn.apply_gradients(state, grads, cfg), metrics


ALGORITHM = Algorithm(
    name="cql",
    config=CQLConfig,
    action_kind="discrete",
    init=init,
    update=update,
    act=dqn.act,
    action_probs=dqn.action_probs,
    q_values=dqn.q_values,
    summary="conservative Q-learning (logsumexp penalty on double DQN)",
    export_graph=dqn.export_graph,
)
