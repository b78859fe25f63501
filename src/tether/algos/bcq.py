"""Discrete batch-constrained Q-learning: a learned model of the behaviour policy rules out
actions it rarely took, and both the backup's max and the policy choose among the rest."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from tether.algos.core import (
    Algorithm,
    Batch,
    Metrics,
    PolicyGraph,
    Spec,
    masked_max,
    ood_q,
    polyak,
    take,
)
from tether.algos.nets import Ensemble, mlp_layers


@dataclass(frozen=True)
class BCQConfig:  # Fujimoto et al. 2019, "Benchmarking Batch Deep RL Algorithms", Alg. 1 (non-Atari)
    threshold: float = 0.3  # τ: allow a where G(a|s) / max_a' G(a'|s) > τ
    gamma: float = 0.99
    learning_rate: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)
    tau: float = 0.005  # Polyak rate of the target network
    logit_penalty: float = 1e-2  # the reference implementation's L2 on G's logits
    huber_delta: float = 1.0


class BCQState(NamedTuple):
    params: dict  # member 0 of the ensemble is Q(s, ·), member 1 the logits of G(· | s)
    target_params: dict
    opt_state: optax.OptState


def _net(spec: Spec, cfg: BCQConfig) -> Ensemble:
    # Q and G have the same shape, so they run as one stacked network
    return Ensemble(hidden=cfg.hidden, out=spec.num_actions, size=2)


def _optimizer(cfg: BCQConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate)


def init(key: jax.Array, spec: Spec, cfg: BCQConfig) -> BCQState:
    params = _net(spec, cfg).init(key, jnp.zeros((1, spec.obs_dim)))
    return BCQState(params, params, _optimizer(cfg).init(params))


def allowed(logits: jax.Array, threshold: float) -> jax.Array:
    """Actions whose behaviour probability is above τ times the most likely action's."""
    probs = jax.nn.softmax(logits)
    return probs / probs.max(axis=-1, keepdims=True) > threshold


def constrained_argmax(q: jax.Array, logits: jax.Array, threshold: float) -> jax.Array:
    return jnp.argmax(jnp.where(allowed(logits, threshold), q, -jnp.inf), axis=-1)


def update(state: BCQState, batch: Batch, cfg: BCQConfig, spec: Spec) -> tuple[BCQState, Metrics]:
    net = _net(spec, cfg)
    q_next, logits_next = net.apply(state.params, batch.next_observations)
    q_next_target = net.apply(state.target_params, batch.next_observations)[0]
    best = constrained_argmax(q_next, logits_next, cfg.threshold)
    target = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * take(q_next_target, best)

    def loss_fn(params):
        q, logits = net.apply(params, batch.observations)
        q_data = take(q, batch.actions)
        td = q_data - target
        q_loss = optax.huber_loss(td, delta=cfg.huber_delta).mean()
        bc_loss = optax.softmax_cross_entropy_with_integer_labels(logits, batch.actions).mean()
        loss = q_loss + bc_loss + cfg.logit_penalty * jnp.mean(logits**2)
        return loss, {"q": q, "logits": logits, "q_data": q_data, "td": td, "q_loss": q_loss, "bc_loss": bc_loss}

    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    q, logits = aux["q"], aux["logits"]
    updates, opt_state = _optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    mask = allowed(logits, cfg.threshold)
    metrics = {
        "loss": loss,
        "q_loss": aux["q_loss"],
        "bc_loss": aux["bc_loss"],
        "q_data": aux["q_data"].mean(),
        "q_ood": ood_q(q, batch.actions).mean(),
        "q_policy": masked_max(q, mask).mean(),
        "allowed_frac": mask.mean(),
        "td_error": jnp.abs(aux["td"]).mean(),
    }
    return BCQState(params, polyak(state.target_params, params, cfg.tau), opt_state), metrics


def act(state: BCQState, obs: jax.Array, cfg: BCQConfig, spec: Spec) -> jax.Array:
    q, logits = _net(spec, cfg).apply(state.params, obs)
    return constrained_argmax(q, logits, cfg.threshold)


def action_probs(state: BCQState, obs: jax.Array, cfg: BCQConfig, spec: Spec) -> jax.Array:
    return jax.nn.one_hot(act(state, obs, cfg, spec), spec.num_actions)


def q_values(state: BCQState, obs: jax.Array, cfg: BCQConfig, spec: Spec) -> jax.Array:
    return _net(spec, cfg).apply(state.params, obs)[0]


def export_graph(state: BCQState, cfg: BCQConfig, spec: Spec) -> PolicyGraph:
    nets = {"q_values": mlp_layers(state.params, member=0),
            "behavior_logits": mlp_layers(state.params, member=1)}
    return PolicyGraph(nets, rule="constrained_argmax", score="q_values", behavior="behavior_logits",
                       threshold=cfg.threshold)


ALGORITHM = Algorithm(
    name="bcq",
    config=BCQConfig,
    action_kind="discrete",
    init=init,
    update=update,
    act=act,
    action_probs=action_probs,
    q_values=q_values,
    summary="batch-constrained Q-learning (behaviour-model threshold on the max)",
    export_graph=export_graph,
)
