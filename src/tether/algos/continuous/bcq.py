"""Continuous batch-constrained Q-learning: a VAE of the logged actions proposes candidates near
the data, a perturbation network moves each by at most Φ, and both the backup and the policy pick
the best candidate by Q, so the max never reaches far from the actions the data shows."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from tether.algos.continuous.common import METRIC_ROWS, pairs, random_actions, value_metrics
from tether.algos.core import Algorithm, Batch, Metrics, Spec, polyak
from tether.algos.nets import MLP, Critic


@dataclass(frozen=True)
class BCQConfig:  # Fujimoto et al. 2019, "Off-Policy Deep RL without Exploration", Alg. 1, Eq. 13
    phi: float = 0.05  # Φ: the largest perturbation, in unit actions
    lmbda: float = 0.75  # λ: soft clipped double Q in the target (Eq. 13)
    num_samples: int = 10  # n: VAE candidates per state, in the backup and in the policy
    gamma: float = 0.99
    tau: float = 0.005
    learning_rate: float = 1e-3  # Adam for the VAE, actor and critics (the authors' code)
    hidden: tuple[int, ...] = (256, 256)  # actor and critics
    vae_hidden: tuple[int, ...] = (750, 750)  # the paper's VAE
    latent_clip: float = 0.5  # decoder samples z ~ N(0, 1) clipped to [−0.5, 0.5]
    normalize_observations: bool = False


class VAE(nn.Module):
    """G_ω(a | s): an encoder of (s, a) to a diagonal Gaussian latent and a tanh decoder."""

    hidden: tuple[int, ...]
    act_dim: int

    def setup(self):
        self.encoder = MLP(self.hidden, 4 * self.act_dim)  # latent dim 2·act_dim: mean and log std
        self.decoder = MLP(self.hidden, self.act_dim)

    def __call__(self, obs, actions, key):
        mean, log_std = jnp.split(self.encoder(jnp.concatenate([obs, actions], -1)), 2, axis=-1)
        log_std = jnp.clip(log_std, -4.0, 15.0)
        z = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return self.decode(obs, z), mean, log_std

    def decode(self, obs, z):
        return jnp.tanh(self.decoder(jnp.concatenate([obs, z], -1)))


class Perturbation(nn.Module):
    """ξ_φ(s, a, Φ) ∈ [−Φ, Φ]: the candidate plus it, clipped to the action range."""

    hidden: tuple[int, ...]
    act_dim: int
    phi: float

    @nn.compact
    def __call__(self, obs, actions):
        xi = self.phi * jnp.tanh(MLP(self.hidden, self.act_dim)(jnp.concatenate([obs, actions], -1)))
        return jnp.clip(actions + xi, -1.0, 1.0)


class BCQState(NamedTuple):
    params: dict  # {"vae", "actor": perturbation, "critic": twin critics as one stacked network}
    target_actor: dict
    target_critic: dict
    opt_state: optax.OptState
    key: jax.Array


def nets(spec: Spec, cfg: BCQConfig):
    return (VAE(cfg.vae_hidden, spec.act_dim), Perturbation(cfg.hidden, spec.act_dim, cfg.phi),
            Critic(cfg.hidden, 2))


def init(key: jax.Array, spec: Spec, cfg: BCQConfig) -> BCQState:
    kv, ka, kc, kz, key = jax.random.split(key, 5)
    vae, actor, critic = nets(spec, cfg)
    obs, act = jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
    params = {"vae": vae.init(kv, obs, act, kz), "actor": actor.init(ka, obs, act),
              "critic": critic.init(kc, obs, act)}
    return BCQState(params, params["actor"], params["critic"], optax.adam(cfg.learning_rate).init(params), key)


def candidates(vae_params, actor_params, obs, key, cfg: BCQConfig, spec: Spec) -> jax.Array:
    """n perturbed VAE samples per state: [n, B, a]."""
    vae, actor, _ = nets(spec, cfg)
    shape = (cfg.num_samples, obs.shape[0], 2 * spec.act_dim)
    z = jnp.clip(jax.random.normal(key, shape), -cfg.latent_clip, cfg.latent_clip)
    obs_n = jnp.broadcast_to(obs, (cfg.num_samples,) + obs.shape)
    sampled = vae.apply(vae_params, obs_n, z, method=VAE.decode)
    return actor.apply(actor_params, obs_n, sampled)


def vae_loss(params, b: Batch, cfg: BCQConfig, spec: Spec, key) -> tuple[jax.Array, jax.Array]:
    """The generative model of the logged actions: reconstruction plus ½ KL to N(0, I); and the
    encoder's mean, whose shape is the latent's."""
    recon, mean, log_std = nets(spec, cfg)[0].apply(params["vae"], b.observations, b.actions, key)
    kl = -0.5 * (1.0 + 2.0 * log_std - mean**2 - jnp.exp(2.0 * log_std)).mean()
    return ((recon - b.actions) ** 2).mean() + 0.5 * kl, mean


def critic_loss(params, b: Batch, target: jax.Array, cfg: BCQConfig, spec: Spec) -> tuple[jax.Array, jax.Array]:
    """Σ_j E[(Q_j(s, a) − y)²], and Q at the data [2, B]."""
    q_data = nets(spec, cfg)[2].apply(params["critic"], b.observations, b.actions)
    return ((q_data - target) ** 2).mean(axis=1).sum(), q_data


def perturbation_loss(params, b: Batch, latent_shape, cfg: BCQConfig, spec: Spec, key) -> tuple[jax.Array, jax.Array]:
    """max_φ Q_θ1(s, a + ξ_φ(s, a, Φ)) over VAE samples a, the VAE and critics held constant;
    and min_j Q_j at the perturbed actions."""
    vae, actor, critic = nets(spec, cfg)
    z = jnp.clip(jax.random.normal(key, latent_shape), -cfg.latent_clip, cfg.latent_clip)
    sampled = jax.lax.stop_gradient(vae.apply(params["vae"], b.observations, z, method=VAE.decode))
    a_pi = actor.apply(params["actor"], b.observations, sampled)
    q_pi = critic.apply(jax.lax.stop_gradient(params["critic"]), b.observations, a_pi)
    return -q_pi[0].mean(), q_pi.min(0)


def update(state: BCQState, b: Batch, cfg: BCQConfig, spec: Spec) -> tuple[BCQState, Metrics]:
    critic = nets(spec, cfg)[2]
    key, k_next, k_vae, k_pi, k_rand = jax.random.split(state.key, 5)

    # y = r + γ max_{a_i} [λ min_j Q'_j(s', a_i) + (1 − λ) max_j Q'_j(s', a_i)] (Eq. 13)
    a_next = candidates(state.params["vae"], state.target_actor, b.next_observations, k_next, cfg, spec)
    q_next = critic.apply(state.target_critic, *pairs(b.next_observations, a_next))  # [2, n, B]
    soft = cfg.lmbda * q_next.min(0) + (1.0 - cfg.lmbda) * q_next.max(0)
    target = b.rewards + cfg.gamma * (1.0 - b.terminals) * soft.max(0)

    # the VAE, the critics and the perturbation touch disjoint parameters: one gradient of the sum
    def loss_fn(params):
        v_loss, latent = vae_loss(params, b, cfg, spec, k_vae)
        q_loss, q_data = critic_loss(params, b, target, cfg, spec)
        a_loss, q_policy = perturbation_loss(params, b, latent.shape, cfg, spec, k_pi)
        aux = {"q_data": q_data, "q_policy": q_policy, "vae_loss": v_loss, "q_loss": q_loss, "actor_loss": a_loss}
        return v_loss + q_loss + a_loss, aux

    (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = optax.adam(cfg.learning_rate).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    rows = b.observations[:METRIC_ROWS]
    q_random = critic.apply(state.params["critic"],
                            *pairs(rows, random_actions(k_rand, (rows.shape[0], spec.act_dim)))).min(0)
    q_data = aux["q_data"]
    metrics = {"loss": aux["q_loss"], "q_loss": aux["q_loss"], "vae_loss": aux["vae_loss"],
               "actor_loss": aux["actor_loss"],
               **value_metrics(q_data.min(0), q_random, aux["q_policy"], q_data - target)}
    new = BCQState(params, polyak(state.target_actor, params["actor"], cfg.tau),
                   polyak(state.target_critic, params["critic"], cfg.tau), opt_state, key)
    return new, metrics


def act(state: BCQState, x: jax.Array, cfg: BCQConfig, spec: Spec) -> jax.Array:
    """The best of n perturbed VAE candidates by Q_1; the candidates' noise is fixed (key 0), so
    the policy is a deterministic function of the state."""
    a = candidates(state.params["vae"], state.params["actor"], x, jax.random.PRNGKey(0), cfg, spec)
    q1 = nets(spec, cfg)[2].apply(state.params["critic"], *pairs(x, a))[0]  # [n, B]
    return jnp.take_along_axis(a, jnp.argmax(q1, axis=0)[None, :, None], axis=0)[0]


def q_at(state: BCQState, x: jax.Array, actions: jax.Array, cfg: BCQConfig, spec: Spec) -> jax.Array:
    return nets(spec, cfg)[2].apply(state.params["critic"], x, actions).min(0)


ALGORITHM = Algorithm(
    name="bcq",
    config=BCQConfig,
    action_kind="continuous",
    init=init,
    update=update,
    act=act,
    q_at=q_at,
    summary="batch-constrained Q-learning (VAE candidates, perturbation ≤ Φ, best by Q)",
)
