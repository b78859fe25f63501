"""Discrete implicit Q-learning: the backup never takes a max over actions. V is an upper
expectile of Q at the logged actions, Q regresses on r + γ V(s'), and the policy is the logged
actions reweighted by their advantage."""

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
    advantage_weights,
    ood_q,
    polyak,
    take,
)
from tether.algos.nets import MLP, Ensemble, mlp_layers


@dataclass(frozen=True)
class IQLConfig:  # Kostrikov et al. 2021, "Offline RL with Implicit Q-Learning", Eqs. 5–7
    expectile: float = 0.7  # τ in Eq. 5
    beta: float = 3.0  # inverse temperature β in Eq. 7
    gamma: float = 0.99
    learning_rate: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)
    tau: float = 0.005  # Polyak rate of the target critics
    max_weight: float = 100.0  # the reference implementation's clip on exp(β A)


class IQLState(NamedTuple):
    params: dict  # {"q": twin critics, "v": value, "pi": policy logits}
    target_q: dict
    opt_state: optax.OptState


def _nets(spec: Spec, cfg: IQLConfig):
    n = spec.num_actions
    return Ensemble(cfg.hidden, n, 2), MLP(cfg.hidden, 1), MLP(cfg.hidden, n)


def _optimizer(cfg: IQLConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate)


def init(key: jax.Array, spec: Spec, cfg: IQLConfig) -> IQLState:
    x = jnp.zeros((1, spec.obs_dim))
    kq, kv, kp = jax.random.split(key, 3)
    q, v, pi = _nets(spec, cfg)
    params = {"q": q.init(kq, x), "v": v.init(kv, x), "pi": pi.init(kp, x)}
    return IQLState(params, params["q"], _optimizer(cfg).init(params))


def expectile_loss(diff: jax.Array, expectile: float) -> jax.Array:
    """L_2^τ(u) = |τ − 1(u < 0)| u² (Eq. 5), u = Q − V."""
    weight = jnp.where(diff > 0, expectile, 1.0 - expectile)
    return weight * diff**2


def value_loss(v_net, v_params, observations: jax.Array, q_target: jax.Array,
               expectile: float) -> tuple[jax.Array, jax.Array]:
    """E[L₂^τ(min_i Q'_i(s, a) − V(s))] (Eq. 5): V is an upper expectile of Q at the logged
    actions; and V(s). Continuous IQL's too."""
    v = v_net.apply(v_params, observations)[:, 0]
    return expectile_loss(q_target - v, expectile).mean(), v


def q_loss(params, batch: Batch, cfg: IQLConfig, spec: Spec) -> tuple[jax.Array, Metrics]:
    """Σ_i E[(Q_i(s, a) − r − γ (1 − d) V(s'))²], V(s') held constant (Eq. 6)."""
    q_net, v_net, _ = _nets(spec, cfg)
    v_next = jax.lax.stop_gradient(v_net.apply(params["v"], batch.next_observations)[:, 0])
    backup = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * v_next
    q_all = q_net.apply(params["q"], batch.observations)  # [2, B, n]
    q_data = jax.vmap(take, in_axes=(0, None))(q_all, batch.actions)
    loss = ((q_data - backup) ** 2).mean(axis=1).sum()
    return loss, {"q_min": q_all.min(axis=0), "q_data": q_data, "backup": backup}


def actor_loss(params, batch: Batch, adv: jax.Array, cfg: IQLConfig, spec: Spec) -> tuple[jax.Array, Metrics]:
    """−E[min(exp(β A), max_weight) log π(a|s)] (Eq. 7)."""
    weight, weight_metrics = advantage_weights(cfg.beta * adv, cfg.max_weight)
    logp = jax.nn.log_softmax(_nets(spec, cfg)[2].apply(params["pi"], batch.observations))
    return -(weight * take(logp, batch.actions)).mean(), weight_metrics


def update(state: IQLState, batch: Batch, cfg: IQLConfig, spec: Spec) -> tuple[IQLState, Metrics]:
    q_net = _nets(spec, cfg)[0]
    q_target = take(q_net.apply(state.target_q, batch.observations).min(axis=0), batch.actions)

    # The three losses touch disjoint parameters, so one gradient of their sum is the three
    # updates of the paper taken at once (Adam is per-parameter).
    def loss_fn(params):
        v_loss, v = value_loss(_nets(spec, cfg)[1], params["v"], batch.observations, q_target, cfg.expectile)
        critic, backed = q_loss(params, batch, cfg, spec)
        adv = jax.lax.stop_gradient(q_target - v)
        a_loss, weight_metrics = actor_loss(params, batch, adv, cfg, spec)
        aux = {"v": v, "adv": adv, "v_loss": v_loss, "q_loss": critic, "actor_loss": a_loss,
               **backed, **weight_metrics}
        return critic + v_loss + a_loss, aux

    (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = _optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    q_min = aux["q_min"]
    metrics = {
        "loss": aux["q_loss"] + aux["v_loss"],
        "q_loss": aux["q_loss"],
        "v_loss": aux["v_loss"],
        "actor_loss": aux["actor_loss"],
        "q_data": take(q_min, batch.actions).mean(),
        "q_ood": ood_q(q_min, batch.actions).mean(),
        "v": aux["v"].mean(),
        "advantage": aux["adv"].mean(),
        "td_error": jnp.abs(aux["q_data"] - aux["backup"]).mean(),
        "weight_ess": aux["weight_ess"],
        "weight_clipped": aux["weight_clipped"],
    }
    return IQLState(params, polyak(state.target_q, params["q"], cfg.tau), opt_state), metrics


def action_probs(state: IQLState, obs: jax.Array, cfg: IQLConfig, spec: Spec) -> jax.Array:
    return jax.nn.softmax(_nets(spec, cfg)[2].apply(state.params["pi"], obs))


def act(state: IQLState, obs: jax.Array, cfg: IQLConfig, spec: Spec) -> jax.Array:
    return jnp.argmax(_nets(spec, cfg)[2].apply(state.params["pi"], obs), axis=-1)


def q_values(state: IQLState, obs: jax.Array, cfg: IQLConfig, spec: Spec) -> jax.Array:
    return _nets(spec, cfg)[0].apply(state.params["q"], obs).min(axis=0)


def export_graph(state: IQLState, cfg: IQLConfig, spec: Spec) -> PolicyGraph:
    return PolicyGraph({"logits": mlp_layers(state.params["pi"])}, rule="argmax", score="logits")


ALGORITHM = Algorithm(
    name="iql",
    config=IQLConfig,
    action_kind="discrete",
    init=init,
    update=update,
    act=act,
    action_probs=action_probs,
    q_values=q_values,
    summary="implicit Q-learning (expectile V, advantage-weighted categorical policy)",
    export_graph=export_graph,
)
