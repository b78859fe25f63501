"""SAC run offline with no constraint: the naive stochastic baseline. Its actor maximises Q plus
entropy, and offline the Q it climbs is extrapolated on actions the data never shows."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from tether.algos.continuous.common import METRIC_ROWS, pairs, random_actions, value_metrics
from tether.algos.core import Algorithm, Batch, Metrics, Spec, polyak, tanh_actor_graph
from tether.algos.nets import Critic, TanhGaussianActor, sample_tanh_gaussian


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


def nets(spec: Spec, cfg) -> tuple[TanhGaussianActor, Critic]:
    return TanhGaussianActor(cfg.hidden, spec.act_dim), Critic(cfg.hidden, cfg.num_critics)


Extras = Callable[[object], dict[str, float]]  # cfg -> {name: learning rate}: scalars a variant adds


def no_extras(cfg) -> dict[str, float]:
    return {}


def optimizer(cfg, extras: Extras = no_extras) -> optax.GradientTransformation:
    """Adam per part, each at its own rate (one optimiser state for all of them)."""
    rates = {"actor": cfg.actor_learning_rate, "critic": cfg.critic_learning_rate,
             "log_alpha": cfg.alpha_learning_rate, **extras(cfg)}
    return optax.multi_transform({k: optax.adam(v) for k, v in rates.items()},
                                 lambda params: {k: k for k in params})


def make_init(extras: Extras = no_extras):
    """SAC's init, with the scalars a variant learns besides SAC's (CQL's Lagrange log α′)
    starting at 0 among the parameters."""

    def init(key: jax.Array, spec: Spec, cfg) -> SACState:
        ka, kc, key = jax.random.split(key, 3)
        pi, q = nets(spec, cfg)
        obs, act = jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
        params = {"actor": pi.init(ka, obs), "critic": q.init(kc, obs, act),
                  "log_alpha": jnp.log(jnp.asarray(cfg.init_alpha, jnp.float32)),
                  **{k: jnp.zeros((), jnp.float32) for k in extras(cfg)}}
        return SACState(params, params["critic"], optimizer(cfg, extras).init(params),
                        jnp.zeros((), jnp.int32), key)

    return init


init = make_init()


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


def critic_loss(params, b: Batch, target: jax.Array, cfg, spec: Spec) -> tuple[jax.Array, jax.Array]:
    """Σ_i E[(Q_i(s, a) − y)²] (Eq. 5), and Q at the data [N, B]."""
    q_data = nets(spec, cfg)[1].apply(params["critic"], b.observations, b.actions)
    return ((q_data - target) ** 2).mean(axis=1).sum(), q_data


def actor_loss(params, b: Batch, cfg, spec: Spec, key) -> tuple[jax.Array, Metrics]:
    """E[α log π(a|s) − min_i Q_i(s, a)], a ~ π(s) (Eq. 7), α and the critics held constant;
    and the sample's log-density and Q, which the temperature and the metrics use."""
    pi, q = nets(spec, cfg)
    alpha = jnp.exp(jax.lax.stop_gradient(params["log_alpha"]))
    a_pi, logp = sample_tanh_gaussian(key, *pi.apply(params["actor"], b.observations))
    q_pi = q.apply(jax.lax.stop_gradient(params["critic"]), b.observations, a_pi).min(0)
    return (alpha * logp - q_pi).mean(), {"logp": logp, "q_pi": q_pi, "alpha": alpha}


def temperature_loss(params, logp: jax.Array, cfg, spec: Spec) -> jax.Array:
    """−E[log α (log π(a|s) + H̄)] (Eq. 18), on log α so that α stays positive."""
    return -(params["log_alpha"] * jax.lax.stop_gradient(logp + target_entropy(cfg, spec))).mean()


class Penalty(NamedTuple):
    """A term a variant adds to the critic loss: `loss` is differentiated; `value` is what the
    run's "loss" metric adds (CQL's Lagrange form has a dual term that cancels in value)."""

    loss: jax.Array
    value: jax.Array
    metrics: Metrics


def no_penalty(params, q_data, b: Batch, cfg, spec: Spec, key) -> Penalty:
    return Penalty(jnp.zeros(()), jnp.zeros(()), {})


def sac_actor(params, b: Batch, state: SACState, loss: jax.Array, cfg, spec: Spec, logp, alpha) -> jax.Array:
    return loss


def make_update(critic_penalty=no_penalty, entropy_backup: bool = True, actor=sac_actor,
                extras: Extras = no_extras):
    """SAC's update with a penalty added to the critic loss (CQL's conservative term, EDAC's
    diversity term), as critic_penalty(params, Q at the data [N, B], batch, cfg, spec, key) ->
    Penalty; its loss may also train the variant's extra scalars (`extras`, as in make_init).
    actor(params, batch, state, SAC's actor loss, cfg, spec, log π, α) -> the actor loss used
    (CQL's behaviour-cloning start replaces it for its first updates)."""

    def update(state: SACState, b: Batch, cfg, spec: Spec) -> tuple[SACState, Metrics]:
        q = nets(spec, cfg)[1]
        key, k_next, k_pi, k_pen, k_rand = jax.random.split(state.key, 5)
        target = soft_target(state.params, state.target_critic, b, cfg, spec, k_next, entropy_backup)

        # Actor, critic and temperature losses touch disjoint parameters (each sees the others
        # through stop_gradient), so one gradient of their sum is the paper's three updates.
        def loss_fn(params):
            c_loss, q_data = critic_loss(params, b, target, cfg, spec)
            penalty = critic_penalty(params, q_data, b, cfg, spec, k_pen)
            a_loss, sampled = actor_loss(params, b, cfg, spec, k_pi)
            a_loss = actor(params, b, state, a_loss, cfg, spec, sampled["logp"], sampled["alpha"])
            t_loss = temperature_loss(params, sampled["logp"], cfg, spec)
            aux = {"q_data": q_data, "critic_loss": c_loss, "penalty": penalty, "actor_loss": a_loss,
                   "alpha_loss": t_loss, **sampled}
            return c_loss + penalty.loss + a_loss + t_loss, aux

        (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = optimizer(cfg, extras).update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        rows = b.observations[:METRIC_ROWS]
        q_random = q.apply(state.params["critic"],
                           *pairs(rows, random_actions(k_rand, (rows.shape[0], spec.act_dim)))).min(0)
        penalty, q_data = aux["penalty"], aux["q_data"]
        metrics = {
            "loss": aux["critic_loss"] + penalty.value, "critic_loss": aux["critic_loss"],
            "actor_loss": aux["actor_loss"], "alpha_loss": aux["alpha_loss"],
            "alpha": jnp.exp(state.params["log_alpha"]), "entropy": -aux["logp"].mean(),
            **penalty.metrics, **value_metrics(q_data.min(0), q_random, aux["q_pi"], q_data - target),
        }
        new = SACState(params, polyak(state.target_critic, params["critic"], cfg.tau), opt_state,
                       state.step + 1, key)
        return new, metrics

    return update


update = make_update()


def act(state: SACState, x: jax.Array, cfg, spec: Spec) -> jax.Array:
    """The policy's mode, tanh(mean): the deterministic evaluation policy of the paper."""
    mean, _ = nets(spec, cfg)[0].apply(state.params["actor"], x)
    return jnp.tanh(mean)


def explore(state: SACState, x: jax.Array, key: jax.Array, cfg, spec: Spec) -> jax.Array:
    """A sample a = tanh(u), u ~ N(mean, std): how SAC acts while it collects data online."""
    mean, log_std = nets(spec, cfg)[0].apply(state.params["actor"], x)
    return sample_tanh_gaussian(key, mean, log_std)[0]


def action_dist(state: SACState, x: jax.Array, cfg, spec: Spec) -> tuple[jax.Array, jax.Array]:
    """The actor's Gaussian before its tanh squash (the policy explore samples)."""
    mean, log_std = nets(spec, cfg)[0].apply(state.params["actor"], x)
    return mean, jnp.exp(log_std)


def q_at(state: SACState, x: jax.Array, actions: jax.Array, cfg, spec: Spec) -> jax.Array:
    return nets(spec, cfg)[1].apply(state.params["critic"], x, actions).min(0)


def export_graph(state: SACState, cfg, spec: Spec):
    return tanh_actor_graph(state.params["actor"], spec)


ALGORITHM = Algorithm(
    name="sac",
    config=SACConfig,
    action_kind="continuous",
    init=init,
    update=update,
    act=act,
    export_graph=export_graph,
    q_at=q_at,
    explore=explore,
    action_dist=action_dist,
    squash="tanh",
    summary="SAC offline with no constraint (the naive stochastic baseline, automatic entropy α)",
)
