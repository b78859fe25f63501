"""Advantage-weighted actor-critic: the critic evaluates the current policy (twin Q, actions
sampled from it at s'), and the actor is the logged actions reweighted by exp(A / λ), with
A = Q(s, a_data) − Q(s, a ~ π(s)): a policy-improvement step that never leaves the data's actions."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from tether.algos.continuous.common import METRIC_ROWS, pairs, random_actions, value_metrics
from tether.algos.core import (
    Algorithm,
    Batch,
    Metrics,
    Spec,
    advantage_weights,
    polyak,
    tanh_actor_graph,
)
from tether.algos.nets import Critic, GaussianActor, gaussian_log_prob


@dataclass(frozen=True)
class AWACConfig:  # Nair et al. 2020, "AWAC: Accelerating Online RL with Offline Datasets", Eqs. 9–10, Alg. 1
    awac_lambda: float = 1.0  # λ: temperature of the advantage weights exp(A / λ)
    max_weight: float = 100.0  # clip on the weights (as IQL's; the reference code's exp_adv_max)
    gamma: float = 0.99
    tau: float = 0.005
    learning_rate: float = 3e-4  # Adam, actor and critics
    hidden: tuple[int, ...] = (256, 256)
    normalize_observations: bool = False


class AWACState(NamedTuple):
    params: dict  # {"q": twin critics as one stacked network, "pi": Gaussian actor}
    target_q: dict
    opt_state: optax.OptState
    key: jax.Array


def nets(spec: Spec, cfg: AWACConfig):
    return Critic(cfg.hidden, 2), GaussianActor(cfg.hidden, spec.act_dim)


def init(key: jax.Array, spec: Spec, cfg: AWACConfig) -> AWACState:
    kq, kp, key = jax.random.split(key, 3)
    q, pi = nets(spec, cfg)
    obs, act = jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
    params = {"q": q.init(kq, obs, act), "pi": pi.init(kp, obs)}
    return AWACState(params, params["q"], optax.adam(cfg.learning_rate).init(params), key)


def _sample(key, mean, log_std):
    return jnp.clip(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), -1.0, 1.0)


def critic_loss(params, b: Batch, target: jax.Array, cfg: AWACConfig, spec: Spec) -> tuple[jax.Array, jax.Array]:
    """Σ_i E[(Q_i(s, a) − y)²] against the policy-evaluation target (Eq. 9), and Q at the data."""
    q_data = nets(spec, cfg)[0].apply(params["q"], b.observations, b.actions)  # [2, B]
    return ((q_data - target) ** 2).mean(axis=1).sum(), q_data


def actor_loss(params, b: Batch, q_data: jax.Array, cfg: AWACConfig, spec: Spec, key) -> tuple[jax.Array, Metrics]:
    """−E[min(exp(A / λ), max_weight) log π(a|s)] with A(s, a) = Q(s, a) − Q(s, a ~ π(s)) (Eq. 10),
    the critics held constant."""
    q_net, pi_net = nets(spec, cfg)
    mean, log_std = pi_net.apply(params["pi"], b.observations)
    a_pi = jax.lax.stop_gradient(_sample(key, mean, log_std))
    q_pi = q_net.apply(jax.lax.stop_gradient(params["q"]), b.observations, a_pi).min(0)
    adv = jax.lax.stop_gradient(q_data.min(0) - q_pi)  # A(s, a) with V(s) ≈ Q(s, a ~ π)
    weight, weight_metrics = advantage_weights(adv / cfg.awac_lambda, cfg.max_weight)
    loss = -(weight * gaussian_log_prob(mean, log_std, b.actions)).mean()
    return loss, {"mean": mean, "adv": adv, **weight_metrics}


def update(state: AWACState, b: Batch, cfg: AWACConfig, spec: Spec) -> tuple[AWACState, Metrics]:
    q_net, pi_net = nets(spec, cfg)
    key, k_next, k_pi, k_rand = jax.random.split(state.key, 4)
    a_next = _sample(k_next, *pi_net.apply(state.params["pi"], b.next_observations))
    q_next = q_net.apply(state.target_q, b.next_observations, a_next).min(0)
    target = b.rewards + cfg.gamma * (1.0 - b.terminals) * q_next  # policy evaluation (Eq. 9)

    def loss_fn(params):
        q_loss, q_data = critic_loss(params, b, target, cfg, spec)
        a_loss, weighted = actor_loss(params, b, q_data, cfg, spec, k_pi)
        return q_loss + a_loss, {"q_data": q_data, "q_loss": q_loss, "actor_loss": a_loss, **weighted}

    (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = optax.adam(cfg.learning_rate).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    rows = b.observations[:METRIC_ROWS]
    off = jnp.stack([random_actions(k_rand, (rows.shape[0], spec.act_dim)), aux["mean"][:METRIC_ROWS]])
    q_random, q_policy = q_net.apply(state.params["q"], *pairs(rows, jax.lax.stop_gradient(off))).min(0)
    q_data = aux["q_data"]
    metrics = {"loss": aux["q_loss"], "q_loss": aux["q_loss"], "actor_loss": aux["actor_loss"],
               "advantage": aux["adv"].mean(), "weight_ess": aux["weight_ess"],
               "weight_clipped": aux["weight_clipped"],
               **value_metrics(q_data.min(0), q_random, q_policy, q_data - target)}
    return AWACState(params, polyak(state.target_q, params["q"], cfg.tau), opt_state, key), metrics


def act(state: AWACState, x: jax.Array, cfg: AWACConfig, spec: Spec) -> jax.Array:
    return nets(spec, cfg)[1].apply(state.params["pi"], x)[0]


def action_dist(state: AWACState, x: jax.Array, cfg: AWACConfig, spec: Spec) -> tuple[jax.Array, jax.Array]:
    """The actor itself, N(tanh mean, std²), clipped to the bounds when it acts."""
    mean, log_std = nets(spec, cfg)[1].apply(state.params["pi"], x)
    return mean, jnp.exp(log_std)


def q_at(state: AWACState, x: jax.Array, actions: jax.Array, cfg: AWACConfig, spec: Spec) -> jax.Array:
    return nets(spec, cfg)[0].apply(state.params["q"], x, actions).min(0)


def export_graph(state: AWACState, cfg: AWACConfig, spec: Spec):
    return tanh_actor_graph(state.params["pi"], spec)


ALGORITHM = Algorithm(
    name="awac",
    config=AWACConfig,
    action_kind="continuous",
    init=init,
    update=update,
    act=act,
    export_graph=export_graph,
    q_at=q_at,
    action_dist=action_dist,
    summary="advantage-weighted actor-critic (policy-evaluation critic, exp(A/λ)-weighted actor)",
)
