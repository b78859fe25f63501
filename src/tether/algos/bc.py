"""Behavioural cloning for discrete actions: a categorical policy fit to the logged actions.

Safe by construction (it never values an action) and bounded by the behaviour it imitates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from tether.algos.core import Algorithm, Batch, Metrics, PolicyGraph, Spec
from tether.algos.nets import MLP, mlp_layers


@dataclass(frozen=True)
class BCConfig:  # behavioural cloning (Pomerleau 1991): maximum likelihood of the logged actions
    learning_rate: float = 1e-3  # Adam step size
    hidden: tuple[int, ...] = (256, 256)


class BCState(NamedTuple):
    params: dict
    opt_state: optax.OptState


def _net(spec: Spec, cfg: BCConfig) -> MLP:
    return MLP(hidden=cfg.hidden, out=spec.num_actions)


def _optimizer(cfg: BCConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate)


def init(key: jax.Array, spec: Spec, cfg: BCConfig) -> BCState:
    params = _net(spec, cfg).init(key, jnp.zeros((1, spec.obs_dim)))
    return BCState(params, _optimizer(cfg).init(params))


def update(state: BCState, batch: Batch, cfg: BCConfig, spec: Spec) -> tuple[BCState, Metrics]:
    net = _net(spec, cfg)

    def loss_fn(params):
        logits = net.apply(params, batch.observations)
        nll = optax.softmax_cross_entropy_with_integer_labels(logits, batch.actions)
        return nll.mean(), logits

    (loss, logits), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = _optimizer(cfg).update(grads, state.opt_state, state.params)
    logp = jax.nn.log_softmax(logits)
    metrics = {
        "loss": loss,
        "accuracy": (jnp.argmax(logits, -1) == batch.actions).mean(),
        "entropy": -(jnp.exp(logp) * logp).sum(-1).mean(),
    }
    return BCState(optax.apply_updates(state.params, updates), opt_state), metrics


def action_probs(state: BCState, obs: jax.Array, cfg: BCConfig, spec: Spec) -> jax.Array:
    return jax.nn.softmax(_net(spec, cfg).apply(state.params, obs))


def act(state: BCState, obs: jax.Array, cfg: BCConfig, spec: Spec) -> jax.Array:
    return jnp.argmax(_net(spec, cfg).apply(state.params, obs), axis=-1)


def export_graph(state: BCState, cfg: BCConfig, spec: Spec) -> PolicyGraph:
    return PolicyGraph({"logits": mlp_layers(state.params)}, rule="argmax", score="logits")


ALGORITHM = Algorithm(
    name="bc",
    config=BCConfig,
    action_kind="discrete",
    init=init,
    update=update,
    act=act,
    action_probs=action_probs,
    summary="behavioural cloning, categorical policy (the safe, bounded baseline)",
    export_graph=export_graph,
)
