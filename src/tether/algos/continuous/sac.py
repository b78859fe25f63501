"""SAC run offline with no constraint: the naive stochastic baseline. Its actor maximises Q plus
entropy, and offline the Q it climbs is extrapolated on actions the data never shows."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from tether.algos.continuous.common import (
    METRIC_ROWS,
    pairs,
    prepare,
    random_actions,
    value_metrics,
)
from tether.algos.core import (
    Algorithm,
    Batch,
    Metrics,
    Spec,
    from_unit,
    polyak,
    tanh_actor_graph,
    to_unit,
)
from tether.algos.nets import Critic, TanhGaussianPolicy, sample_tanh_gaussian


@dataclass(frozen=True)
class SACConfig:  # Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and Applications", Alg. 1, Eqs. 5–7, 18
    gamma: float = 0.99
    tau: float = 0.005  # target smoothing coefficient
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    alpha_learning_rate: float = 3e-4
    init_alpha: float = 1.0
    target_entropy: float | None = None  # H̄ in Eq. 18; None: −dim(A), the paper's choice
    num_critics: int = 2  # clipped double Q; SAC-N raises it
    hidden: tuple[int, ...] = (256, 256)
    normalize_observations: bool = False


class SACState(NamedTuple):
    params: dict  # {"actor", "critic" (one stacked network of num_critics), "log_alpha"}
    target_critic: dict
    opt_state: optax.OptState
    step: jax.Array
    key: jax.Array


def nets(spec: Spec, cfg) -> tuple[TanhGaussianPolicy, Critic]:
    return TanhGaussianPolicy(cfg.hidden, spec.act_dim), Critic(cfg.hidden, cfg.num_critics)


def optimizer(cfg) -> optax.GradientTransformation:
    """Adam per part, each at its own rate (one optimiser state for the three)."""
    rates = {"actor": cfg.actor_learning_rate, "critic": cfg.critic_learning_rate,
             "log_alpha": cfg.alpha_learning_rate}
    rates.update({k: getattr(cfg, f"{k}_learning_rate") for k in getattr(cfg, "extra_parts", ())})
    return optax.multi_transform({k: optax.adam(v) for k, v in rates.items()},
                                 lambda params: {k: k for k in params})


def init(key: jax.Array, spec: Spec, cfg) -> SACState:
    ka, kc, key = jax.random.split(key, 3)
    pi, q = nets(spec, cfg)
    obs, act = jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
    params = {"actor": pi.init(ka, obs), "critic": q.init(kc, obs, act),
              "log_alpha": jnp.log(jnp.asarray(cfg.init_alpha, jnp.float32))}
    params.update(extra_params(cfg))
    return SACState(params, params["critic"], optimizer(cfg).init(params), jnp.zeros((), jnp.int32), key)


def extra_params(cfg) -> dict:
    """Scalars a variant learns besides SAC's (CQL's Lagrange multiplier)."""
    return {k: jnp.zeros((), jnp.float32) for k in getattr(cfg, "extra_parts", ())}


def target_entropy(cfg, spec: Spec) -> float:
    return -float(spec.act_dim) if cfg.target_entropy is None else float(cfg.target_entropy)


def soft_target(params, target_critic, b: Batch, cfg, spec: Spec, key, entropy_backup: bool = True):
    """y = r + γ (1 − d) (min_i Q'_i(s', a') − α log π(a'|s')), a' ~ π(s') (Eqs. 2–3)."""
    pi, q = nets(spec, cfg)
    a_next, logp_next = sample_tanh_gaussian(key, *pi.apply(params["actor"], b.next_observations))
    q_next = q.apply(target_critic, b.next_observations, a_next).min(0)
    if entropy_backup:
        q_next = q_next - jnp.exp(params["log_alpha"]) * logp_next
    return jax.lax.stop_gradient(b.rewards + cfg.gamma * (1.0 - b.terminals) * q_next)


def no_penalty(params, q_data, b: Batch, cfg, spec: Spec, key) -> tuple[jax.Array, Metrics]:
    return jnp.zeros(()), {}


def make_update(critic_penalty=no_penalty, entropy_backup: bool = True, actor_override=None):
    """SAC's update with a penalty added to the critic loss (CQL's conservative term).

    critic_penalty(params, Q at the data [N, B], batch, cfg, spec, key) -> (loss, metrics); its
    loss may also train the extra parameters (CQL's Lagrange α′; its metric "cql_penalty" is the
    value reported in "loss", as its dual terms cancel in value). actor_override(params, batch,
    state, sac actor loss, cfg, spec) may replace the actor loss (CQL's behaviour-cloning start).
    """

    def update(state: SACState, batch: Batch, cfg, spec: Spec) -> tuple[SACState, Metrics]:
        pi, q = nets(spec, cfg)
        b = prepare(batch, spec)
        key, k_next, k_pi, k_pen, k_rand = jax.random.split(state.key, 5)
        target = soft_target(state.params, state.target_critic, b, cfg, spec, k_next, entropy_backup)
        h_target = target_entropy(cfg, spec)

        # Actor, critic and temperature losses touch disjoint parameters (each sees the others
        # through stop_gradient), so one gradient of their sum is the paper's three updates.
        def loss_fn(params):
            q_data = q.apply(params["critic"], b.observations, b.actions)  # [N, B]
            critic_loss = ((q_data - target) ** 2).mean(axis=1).sum()
            penalty, pen_metrics = critic_penalty(params, q_data, b, cfg, spec, k_pen)

            alpha = jnp.exp(jax.lax.stop_gradient(params["log_alpha"]))
            a_pi, logp = sample_tanh_gaussian(k_pi, *pi.apply(params["actor"], b.observations))
            q_pi = q.apply(jax.lax.stop_gradient(params["critic"]), b.observations, a_pi).min(0)
            actor_loss = (alpha * logp - q_pi).mean()
            if actor_override is not None:
                actor_loss = actor_override(params, b, state, actor_loss, cfg, spec, alpha, logp)
            alpha_loss = -(params["log_alpha"] * jax.lax.stop_gradient(logp + h_target)).mean()
            total = critic_loss + penalty + actor_loss + alpha_loss
            return total, (q_data, q_pi, logp, critic_loss, penalty, actor_loss, alpha_loss, pen_metrics)

        (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        q_data, q_pi, logp, critic_loss, penalty, actor_loss, alpha_loss, pen_metrics = aux
        updates, opt_state = optimizer(cfg).update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        rows = b.observations[:METRIC_ROWS]
        q_random = q.apply(state.params["critic"],
                           *pairs(rows, random_actions(k_rand, (rows.shape[0], spec.act_dim)))).min(0)
        metrics = {
            "loss": critic_loss + pen_metrics.get("cql_penalty", penalty), "critic_loss": critic_loss, "actor_loss": actor_loss,
            "alpha_loss": alpha_loss, "alpha": jnp.exp(state.params["log_alpha"]), "entropy": -logp.mean(),
            **pen_metrics, **value_metrics(q_data.min(0), q_random, q_pi, q_data - target),
        }
        new = SACState(params, polyak(state.target_critic, params["critic"], cfg.tau), opt_state,
                       state.step + 1, key)
        return new, metrics

    return update


update = make_update()


def act(state: SACState, obs: jax.Array, cfg, spec: Spec) -> jax.Array:
    """The policy's mode, tanh(mean): the deterministic evaluation policy of the paper."""
    mean, _ = nets(spec, cfg)[0].apply(state.params["actor"], spec.normalize(obs))
    return from_unit(jnp.tanh(mean), spec.action_space)


def explore(state: SACState, obs: jax.Array, key: jax.Array, cfg, spec: Spec) -> jax.Array:
    """A sample a = tanh(u), u ~ N(mean, std): how SAC acts while it collects data online."""
    mean, log_std = nets(spec, cfg)[0].apply(state.params["actor"], spec.normalize(obs))
    unit, _ = sample_tanh_gaussian(key, mean, log_std)
    return from_unit(unit, spec.action_space)


def action_dist(state: SACState, obs: jax.Array, cfg, spec: Spec) -> tuple[jax.Array, jax.Array]:
    """The actor's Gaussian before its tanh squash, in unit actions (the policy explore samples)."""
    mean, log_std = nets(spec, cfg)[0].apply(state.params["actor"], spec.normalize(obs))
    return mean, jnp.exp(log_std)


def q_at(state: SACState, obs: jax.Array, actions: jax.Array, cfg, spec: Spec) -> jax.Array:
    unit = to_unit(actions, spec.action_space)
    return nets(spec, cfg)[1].apply(state.params["critic"], spec.normalize(obs), unit).min(0)


def policy(state: SACState, cfg, spec: Spec):
    return tanh_actor_graph(state.params["actor"], spec)


ALGORITHM = Algorithm(
    name="sac",
    config=SACConfig,
    action_kind="continuous",
    init=init,
    update=update,
    act=act,
    policy=policy,
    q_at=q_at,
    explore=explore,
    action_dist=action_dist,
    squash="tanh",
    summary="SAC offline with no constraint (the naive stochastic baseline, automatic entropy α)",
)
