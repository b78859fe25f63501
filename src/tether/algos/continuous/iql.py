"""Continuous implicit Q-learning: V is an upper expectile of the twin Q at the logged actions,
Q regresses on r + γ V(s'), and the Gaussian actor is the logged actions reweighted by
exp(β advantage): no action outside the data is ever evaluated in a backup."""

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
from tether.algos.iql import value_loss
from tether.algos.nets import INITS, MLP, Critic, GaussianActor, gaussian_log_prob
from tether.errors import ConfigError


@dataclass(frozen=True)
class IQLConfig:  # Kostrikov et al. 2021, "Offline RL with Implicit Q-Learning", Eqs. 5–7, Appendix B
    expectile: float = 0.7  # τ in Eq. 5 (locomotion)
    beta: float = 3.0  # inverse temperature β in Eq. 7 (locomotion)
    max_weight: float = 100.0  # the clip on exp(β A) in the authors' code
    gamma: float = 0.99
    tau: float = 0.005  # Polyak rate of the target critics
    learning_rate: float = 3e-4  # Adam, for Q, V and the actor
    hidden: tuple[int, ...] = (256, 256)
    normalize_observations: bool = False
    # r ← r · 1000 / (max − min episode return) (Appendix B, locomotion); Q, V and the advantage
    # are learned in those units, so β = 3 weighs any dataset's advantages on one scale
    normalize_rewards: bool = True
    actor_log_std_init: float = 0.0  # the actor's initial log std: 0 in the authors' code (d3rlpy: −1.5)
    # initial weights of every network (tether.algos.nets.INITS): "orthogonal" as the authors' code
    # (kernels of gain √2), "torch" as torch.nn.Linear's default (d3rlpy), "lecun" as Flax's default
    weight_init: str = "orthogonal"

    def __post_init__(self):
        if self.weight_init not in INITS:
            raise ConfigError(f"iql option weight_init must be one of {', '.join(INITS)}, got {self.weight_init!r}")


class IQLState(NamedTuple):
    params: dict  # {"q": twin critics as one stacked network, "v": value, "pi": Gaussian actor}
    target_q: dict
    opt_state: optax.OptState
    key: jax.Array


def nets(spec: Spec, cfg: IQLConfig):
    return (Critic(cfg.hidden, 2, weight_init=cfg.weight_init), MLP(cfg.hidden, 1, weight_init=cfg.weight_init),
            GaussianActor(cfg.hidden, spec.act_dim, cfg.actor_log_std_init, cfg.weight_init))


def _optimizer(cfg: IQLConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate)


def init(key: jax.Array, spec: Spec, cfg: IQLConfig) -> IQLState:
    kq, kv, kp, key = jax.random.split(key, 4)
    q, v, pi = nets(spec, cfg)
    obs, act = jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
    params = {"q": q.init(kq, obs, act), "v": v.init(kv, obs), "pi": pi.init(kp, obs)}
    return IQLState(params, params["q"], _optimizer(cfg).init(params), key)


def q_loss(params, b: Batch, cfg: IQLConfig, spec: Spec) -> tuple[jax.Array, Metrics]:
    """Σ_i E[(Q_i(s, a) − r − γ (1 − d) V(s'))²], V(s') held constant (Eq. 6)."""
    q_net, v_net, _ = nets(spec, cfg)
    v_next = jax.lax.stop_gradient(v_net.apply(params["v"], b.next_observations)[:, 0])
    backup = b.rewards + cfg.gamma * (1.0 - b.terminals) * v_next
    q_data = q_net.apply(params["q"], b.observations, b.actions)  # [2, B]
    return ((q_data - backup) ** 2).mean(axis=1).sum(), {"q_data": q_data, "backup": backup}


def actor_loss(params, b: Batch, adv: jax.Array, cfg: IQLConfig, spec: Spec) -> tuple[jax.Array, Metrics]:
    """−E[min(exp(β A), max_weight) log π(a|s)]: advantage-weighted regression (Eq. 7)."""
    weight, weight_metrics = advantage_weights(cfg.beta * adv, cfg.max_weight)
    mean, log_std = nets(spec, cfg)[2].apply(params["pi"], b.observations)
    return -(weight * gaussian_log_prob(mean, log_std, b.actions)).mean(), {"mean": mean, **weight_metrics}


def update(state: IQLState, b: Batch, cfg: IQLConfig, spec: Spec) -> tuple[IQLState, Metrics]:
    q_net = nets(spec, cfg)[0]
    key, k_rand = jax.random.split(state.key)
    q_target = q_net.apply(state.target_q, b.observations, b.actions).min(0)

    # The three losses touch disjoint parameters, so one gradient of their sum is the paper's
    # three updates taken at once (Adam is per-parameter); V(s') and A are held constant.
    def loss_fn(params):
        v_loss, v = value_loss(nets(spec, cfg)[1], params["v"], b.observations, q_target, cfg.expectile)
        critic, backed = q_loss(params, b, cfg, spec)
        adv = jax.lax.stop_gradient(q_target - v)
        a_loss, weighted = actor_loss(params, b, adv, cfg, spec)
        aux = {"v": v, "adv": adv, "v_loss": v_loss, "q_loss": critic, "actor_loss": a_loss, **backed, **weighted}
        return critic + v_loss + a_loss, aux

    (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = _optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)

    # Q at random and at the policy's actions, on METRIC_ROWS rows in one pass: metrics only
    rows = b.observations[:METRIC_ROWS]
    off = jnp.stack([random_actions(k_rand, (rows.shape[0], spec.act_dim)), aux["mean"][:METRIC_ROWS]])
    q_random, q_policy = q_net.apply(state.params["q"], *pairs(rows, jax.lax.stop_gradient(off))).min(0)
    unscale = 1.0 / spec.reward_scale  # values are reported in the data's reward units
    q_data = aux["q_data"]
    metrics = {
        "loss": aux["q_loss"] + aux["v_loss"],
        "q_loss": aux["q_loss"],
        "v_loss": aux["v_loss"],
        "actor_loss": aux["actor_loss"],
        "v": aux["v"].mean() * unscale,
        "advantage": aux["adv"].mean() * unscale,
        "weight_ess": aux["weight_ess"],
        "weight_clipped": aux["weight_clipped"],
        **value_metrics(q_data.min(0) * unscale, q_random * unscale, q_policy * unscale,
                        (q_data - aux["backup"]) * unscale),
    }
    return IQLState(params, polyak(state.target_q, params["q"], cfg.tau), opt_state, key), metrics


def act(state: IQLState, x: jax.Array, cfg: IQLConfig, spec: Spec) -> jax.Array:
    """The actor's mean: the paper's deterministic evaluation policy."""
    return nets(spec, cfg)[2].apply(state.params["pi"], x)[0]


def action_dist(state: IQLState, x: jax.Array, cfg: IQLConfig, spec: Spec) -> tuple[jax.Array, jax.Array]:
    """The actor itself, N(tanh mean, std²), clipped to the bounds when it acts."""
    mean, log_std = nets(spec, cfg)[2].apply(state.params["pi"], x)
    return mean, jnp.exp(log_std)


def explore(state: IQLState, x: jax.Array, key: jax.Array, cfg: IQLConfig, spec: Spec) -> jax.Array:
    """A draw from the actor, clip(mean + std·ε): how IQL acts while it is fine-tuned online, the
    paper's online fine-tuning setting."""
    mean, std = action_dist(state, x, cfg, spec)
    return jnp.clip(mean + std * jax.random.normal(key, mean.shape), -1.0, 1.0)


def q_at(state: IQLState, x: jax.Array, actions: jax.Array, cfg: IQLConfig, spec: Spec) -> jax.Array:
    """min_i Q_i(s, a) in the learned units (the spec's reward_scale times the data's)."""
    return nets(spec, cfg)[0].apply(state.params["q"], x, actions).min(0)


def export_graph(state: IQLState, cfg: IQLConfig, spec: Spec):
    return tanh_actor_graph(state.params["pi"], spec)


ALGORITHM = Algorithm(
    name="iql",
    config=IQLConfig,
    action_kind="continuous",
    init=init,
    update=update,
    act=act,
    export_graph=export_graph,
    q_at=q_at,
    action_dist=action_dist,
    explore=explore,
    summary="implicit Q-learning (expectile V, twin Q, advantage-weighted Gaussian actor)",
)
