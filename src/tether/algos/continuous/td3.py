"""TD3 run offline with no constraint: the naive continuous baseline. The actor climbs the critic
wherever it leads, and on a fixed dataset it leads to actions the data never shows, whose values
nothing corrects (the lesson's failure, with a gradient instead of a max)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from tether.algos.continuous.common import METRIC_ROWS, pairs, random_actions, value_metrics
from tether.algos.core import Algorithm, Batch, Metrics, Spec, polyak, tanh_actor_graph
from tether.algos.nets import Critic, DeterministicActor


@dataclass(frozen=True)
class TD3Config:  # Fujimoto et al. 2018, "Addressing Function Approximation Error in Actor-Critic Methods", Alg. 1
    gamma: float = 0.99
    tau: float = 0.005  # τ: Polyak rate of both target networks
    policy_noise: float = 0.2  # σ̃: target policy smoothing noise (Eq. 15), in unit actions
    noise_clip: float = 0.5  # c: its clip
    policy_freq: int = 2  # d: critic updates per actor (and target) update
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)
    critic_layer_norm: bool = False  # LayerNorm after each hidden layer of the critics (ReBRAC's); not in the paper
    normalize_observations: bool = False


class TD3State(NamedTuple):
    actor: dict
    critic: dict  # the twin critics, one stacked network
    target_actor: dict
    target_critic: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    step: jax.Array
    key: jax.Array


def nets(spec: Spec, cfg) -> tuple[DeterministicActor, Critic]:
    """The actor and the twin critics; every config built on TD3 has TD3's network options."""
    return DeterministicActor(cfg.hidden, spec.act_dim), Critic(cfg.hidden, 2, layer_norm=cfg.critic_layer_norm)


def init(key: jax.Array, spec: Spec, cfg) -> TD3State:
    ka, kc, key = jax.random.split(key, 3)
    pi, q = nets(spec, cfg)
    obs, act = jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
    actor, critic = pi.init(ka, obs), q.init(kc, obs, act)
    return TD3State(actor, critic, actor, critic, optax.adam(cfg.actor_learning_rate).init(actor),
                    optax.adam(cfg.critic_learning_rate).init(critic), jnp.zeros((), jnp.int32), key)


def smoothed_action(state: TD3State, b: Batch, cfg, spec: Spec, key: jax.Array) -> jax.Array:
    """ã' = clip(π'(s') + clip(ε, −c, c), −1, 1), ε ~ N(0, σ̃²): target policy smoothing (Eq. 15)."""
    a_next = nets(spec, cfg)[0].apply(state.target_actor, b.next_observations)
    noise = jnp.clip(cfg.policy_noise * jax.random.normal(key, a_next.shape), -cfg.noise_clip, cfg.noise_clip)
    return jnp.clip(a_next + noise, -1.0, 1.0)


def smoothed_target(state: TD3State, b: Batch, cfg, spec: Spec, key: jax.Array) -> tuple[jax.Array, Metrics]:
    """y = r + γ (1 − d) min_i Q'_i(s', ã') (Eq. 10), and no metrics of its own."""
    a_next = smoothed_action(state, b, cfg, spec, key)
    q_next = nets(spec, cfg)[1].apply(state.target_critic, b.next_observations, a_next).min(0)
    return b.rewards + cfg.gamma * (1.0 - b.terminals) * q_next, {}


def td3_actor_objective(pi_action, q_pi, b: Batch, cfg) -> tuple[jax.Array, Metrics]:
    """TD3's actor maximises Q_1(s, π(s)) (Alg. 1, the deterministic policy gradient)."""
    return -q_pi[0].mean(), {}


ActorObjective = Callable[[jax.Array, jax.Array, Batch, object], tuple[jax.Array, Metrics]]


def make_update(actor_objective: ActorObjective, target_fn=smoothed_target):
    """TD3's update with the actor's objective (and the critic's target) given, for TD3+BC and
    ReBRAC. objective(π(s) [B, a], both critics at it [2, B], batch, cfg) -> (loss, metrics);
    target_fn(state, batch, cfg, spec, key) -> (y [B], metrics)."""

    def update(state: TD3State, b: Batch, cfg, spec: Spec) -> tuple[TD3State, Metrics]:
        pi, q = nets(spec, cfg)
        key, k_noise, k_rand = jax.random.split(state.key, 3)
        target, target_metrics = target_fn(state, b, cfg, spec, k_noise)

        def critic_loss(params):
            q_data = q.apply(params, b.observations, b.actions)  # [2, B]
            return ((q_data - target) ** 2).mean(axis=1).sum(), q_data

        (q_loss, q_data), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)
        c_updates, critic_opt = optax.adam(cfg.critic_learning_rate).update(c_grads, state.critic_opt)
        critic = optax.apply_updates(state.critic, c_updates)

        def actor_loss(params, bb: Batch):
            a = pi.apply(params, bb.observations)
            q_pi = q.apply(critic, bb.observations, a)
            loss, extra = actor_objective(a, q_pi, bb, cfg)
            return loss, (q_pi.min(0).mean(), extra)

        def delayed(s):  # every policy_freq-th update: the actor and both targets move (Alg. 1)
            (a_loss, aux), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(s.actor, b)
            a_updates, actor_opt = optax.adam(cfg.actor_learning_rate).update(a_grads, s.actor_opt)
            actor = optax.apply_updates(s.actor, a_updates)
            return s._replace(actor=actor, actor_opt=actor_opt,
                              target_actor=polyak(s.target_actor, actor, cfg.tau),
                              target_critic=polyak(s.target_critic, critic, cfg.tau)), (a_loss, aux)

        def skipped(s):  # the others: the actor's objective for the metrics only, on METRIC_ROWS rows
            return s, actor_loss(s.actor, jax.tree.map(lambda x: x[:METRIC_ROWS], b))

        # One seed runs unbatched (train.chunk_runner), so the cond skips the actor's gradient on
        # the updates that would discard it; under several seeds' vmap it becomes a select of both.
        new = state._replace(critic=critic, critic_opt=critic_opt, step=state.step + 1, key=key)
        new, (a_loss, (q_policy, extra)) = jax.lax.cond(state.step % cfg.policy_freq == 0, delayed, skipped, new)
        rows = b.observations[:METRIC_ROWS]
        q_random = q.apply(state.critic, *pairs(rows, random_actions(k_rand, (rows.shape[0], spec.act_dim)))).min(0)
        metrics = {"loss": q_loss, "critic_loss": q_loss, "actor_loss": a_loss, **extra, **target_metrics,
                   **value_metrics(q_data.min(0), q_random, q_policy, q_data - target)}
        return new, metrics

    return update


update = make_update(td3_actor_objective)


def act(state: TD3State, x: jax.Array, cfg, spec: Spec) -> jax.Array:
    return nets(spec, cfg)[0].apply(state.actor, x)


def q_at(state: TD3State, x: jax.Array, actions: jax.Array, cfg, spec: Spec) -> jax.Array:
    return nets(spec, cfg)[1].apply(state.critic, x, actions).min(0)


def export_graph(state: TD3State, cfg, spec: Spec):
    return tanh_actor_graph(state.actor, spec)


ALGORITHM = Algorithm(
    name="td3",
    config=TD3Config,
    action_kind="continuous",
    init=init,
    update=update,
    act=act,
    export_graph=export_graph,
    q_at=q_at,
    summary="TD3 offline with no constraint (the naive baseline: its actor chases unseen actions)",
)
