"""Continuous conservative Q-learning: SAC whose critics are pushed down on a soft maximum over
sampled actions (uniform and the policy's, importance-weighted) and up on the logged ones, so
actions the data never shows cannot look better than those it shows."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from tether.algos.continuous import sac
from tether.algos.continuous.common import pairs, random_actions
from tether.algos.core import Algorithm, Batch, Spec
from tether.algos.nets import sample_tanh_gaussian, tanh_log_prob


@dataclass(frozen=True)
class CQLConfig:  # Kumar et al. 2020, "Conservative Q-Learning for Offline RL", Eq. 4 (CQL(H)), Appendix F
    cql_alpha: float = 5.0  # α: weight of the conservative penalty (the authors' Gym setting)
    num_samples: int = 10  # N actions each from Unif[−1, 1], π(·|s) and π(·|s') in the logsumexp
    temperature: float = 1.0
    importance_sample: bool = True  # the logsumexp estimated with each sample's density (App. F)
    lagrange: bool = False  # tune α′ by dual descent so the penalty's gap stays at target_action_gap
    target_action_gap: float = 5.0  # τ of the Lagrange form
    bc_steps: int = 0  # first updates where the actor clones the data instead (the authors' warm start)
    gamma: float = 0.99
    tau: float = 0.005
    actor_learning_rate: float = 1e-4
    critic_learning_rate: float = 3e-4
    alpha_learning_rate: float = 3e-4
    log_alpha_prime_learning_rate: float = 3e-4
    init_alpha: float = 1.0
    target_entropy: float | None = None
    num_critics: int = 2
    hidden: tuple[int, ...] = (256, 256)
    normalize_observations: bool = False


def lagrange_multiplier(cfg: CQLConfig) -> dict[str, float]:
    """The scalar CQL learns besides SAC's parameters, log α′, at its learning rate."""
    return {"log_alpha_prime": cfg.log_alpha_prime_learning_rate}


def conservative_penalty(params, q_data, b: Batch, cfg: CQLConfig, spec: Spec, key,
                         floor: jax.Array | None = None) -> sac.Penalty:
    """α Σ_i E_s[τ·logsumexp_a(Q_i(s, a)/τ) − Q_i(s, a_data)] over the sampled actions. With a
    `floor` [B] (Cal-QL's), the policy's samples enter as max(Q_i(s, a), floor(s)): the critic is
    not pushed below it there (the uniform samples are left as they are)."""
    pi, q = sac.nets(spec, cfg)
    n, (bsz, dim) = cfg.num_samples, b.actions.shape
    k_rand, k_now, k_next = jax.random.split(key, 3)
    a_rand = random_actions(k_rand, (n, bsz, dim))

    def policy_samples(k, obs):  # N actions per state, not differentiated into the actor
        mean, log_std = jax.lax.stop_gradient(pi.apply(params["actor"], obs))
        keys = jax.random.split(k, n)
        return jax.vmap(lambda kk: sample_tanh_gaussian(kk, mean, log_std))(keys)  # [N, B, a], [N, B]

    a_now, logp_now = policy_samples(k_now, b.observations)
    a_next, logp_next = policy_samples(k_next, b.next_observations)
    actions = jnp.concatenate([a_rand, a_now, a_next])  # [3N, B, a], all at the current state s
    q_sampled = q.apply(params["critic"], *pairs(b.observations, actions))  # [critics, 3N, B]
    bounded = {}
    if floor is not None:
        q_policy = q_sampled[:, n:]
        bounded = {"bound_rate": (q_policy < floor).mean()}  # how often the floor lifted a sample
        q_sampled = jnp.concatenate([q_sampled[:, :n], jnp.maximum(q_policy, floor)], axis=1)
    if cfg.importance_sample:
        log_unif = jnp.full((n, bsz), -dim * jnp.log(2.0))
        log_density = jnp.concatenate([log_unif, logp_now, logp_next])
        lse = jax.nn.logsumexp((q_sampled - log_density) / cfg.temperature, axis=1)
    else:
        lse = jax.nn.logsumexp(q_sampled / cfg.temperature, axis=1) - jnp.log(3.0 * n)
    gap = (cfg.temperature * lse).mean(axis=1) - q_data.mean(axis=1)  # [critics]
    metrics = {"cql_gap": gap.mean(), "q_sampled": q_sampled.min(0).mean(), **bounded}
    if not cfg.lagrange:
        penalty = cfg.cql_alpha * gap.sum()
        return sac.Penalty(penalty, penalty, {**metrics, "cql_penalty": penalty})
    # dual descent: α′ rises while the gap exceeds τ; the critics see α′ as a constant
    alpha_prime = jnp.clip(jnp.exp(params["log_alpha_prime"]), 0.0, 1e6)
    weighted = cfg.cql_alpha * (gap - cfg.target_action_gap)
    critic_term = jax.lax.stop_gradient(alpha_prime) * weighted.sum()
    dual_term = -alpha_prime * jax.lax.stop_gradient(weighted).sum()
    # the two terms cancel in value (not in gradient): the value reported is the critics' term
    return sac.Penalty(critic_term + dual_term, critic_term,
                       {**metrics, "alpha_prime": alpha_prime, "cql_penalty": critic_term})


def behaviour_cloning_start(params, b: Batch, state, actor_loss, cfg: CQLConfig, spec: Spec, logp, alpha):
    """For the first bc_steps updates the actor maximises log π(a_data|s) − α log π (no Q)."""
    if cfg.bc_steps <= 0:
        return actor_loss

    mean, log_std = sac.nets(spec, cfg)[0].apply(params["actor"], b.observations)
    bc_loss = (alpha * logp - tanh_log_prob(mean, log_std, b.actions)).mean()
    return jnp.where(state.step < cfg.bc_steps, bc_loss, actor_loss)


init = sac.make_init(lagrange_multiplier)
update = sac.make_update(conservative_penalty, entropy_backup=False, actor=behaviour_cloning_start,
                         extras=lagrange_multiplier)

ALGORITHM = Algorithm(
    name="cql",
    config=CQLConfig,
    action_kind="continuous",
    init=init,
    update=update,
    act=sac.act,
    export_graph=sac.export_graph,
    q_at=sac.q_at,
    explore=sac.explore,  # fine-tuned online, it acts with SAC's tanh-Gaussian sampler
    action_dist=sac.action_dist,
    squash="tanh",
    summary="conservative Q-learning on SAC (sampled-action logsumexp, optional Lagrange α′)",
)
