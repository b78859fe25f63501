"""ReBRAC: TD3+BC with the design choices later methods added around it: a behaviour-cloning
penalty in the critic's target as well as in the actor (each with its own weight), LayerNorm in
deeper critics, larger batches and learning rates. The critic penalty needs the dataset's next
action, which the engine samples by index like the next observation (Batch.next_actions)."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from tether.algos.continuous import td3
from tether.algos.core import Algorithm, Batch, Metrics, Spec
from tether.errors import ConfigError


@dataclass(frozen=True)
class ReBRACConfig:  # Tarasov et al. 2023, "Revisiting the Minimalist Approach to Offline RL", Eqs. 2–3; defaults as the authors' code
    actor_bc_coef: float = 1.0  # β₁: the actor's penalty (the paper tunes β₁, β₂ per dataset)
    critic_bc_coef: float = 1.0  # β₂: the penalty on ã' in the critic's target
    normalize_q: bool = True  # the Q term scaled by λ = 1 / mean|min_i Q_i(s, π(s))| (as TD3+BC, α = 1)
    critic_layer_norm: bool = True  # LayerNorm after each hidden layer of the critics, not the actor
    gamma: float = 0.99
    tau: float = 0.005
    policy_noise: float = 0.2  # TD3's target smoothing, in unit actions
    noise_clip: float = 0.5
    policy_freq: int = 2  # critic updates per actor (and target) update
    actor_learning_rate: float = 1e-3
    critic_learning_rate: float = 1e-3
    hidden: tuple[int, ...] = (256, 256, 256)  # actor and critics: 3 hidden layers
    normalize_observations: bool = False  # the authors' default (normalize_states: false)
    # The paper trains on batches of 1024; the engine's batch size stays the user's setting
    # (--batch-size 1024 for the paper's).


def actor_objective(pi_action: jax.Array, q_pi: jax.Array, b: Batch, cfg: ReBRACConfig) -> tuple[jax.Array, Metrics]:
    """π = argmax E[λ min_i Q_i(s, π(s)) − β₁ ‖π(s) − a‖²] (Eq. 2), λ not differentiated."""
    q = q_pi.min(0)
    lam = jax.lax.stop_gradient(1.0 / jnp.abs(q).mean()) if cfg.normalize_q else jnp.ones(())
    bc = ((pi_action - b.actions) ** 2).sum(-1)  # summed over dimensions, as the authors' code
    return (cfg.actor_bc_coef * bc - lam * q).mean(), {"actor_bc": bc.mean(), "lambda": lam}


def penalised_target(state: td3.TD3State, b: Batch, cfg: ReBRACConfig, spec: Spec,
                     key: jax.Array) -> tuple[jax.Array, Metrics]:
    """y = r + γ (1 − d) (min_i Q'_i(s', ã') − β₂ ‖ã' − a'‖²), a' the dataset's next action and
    ã' TD3's smoothed target action (Eq. 3). Where the data logs no next action (an episode's
    last step) the penalty is 0, as if a' were ã' itself."""
    if b.next_actions is None:
        raise ConfigError("rebrac needs the dataset's next actions, and this data source has none")
    a_next = td3.smoothed_action(state, b, cfg, spec, key)
    q_next = td3.nets(spec, cfg)[1].apply(state.target_critic, b.next_observations, a_next).min(0)
    logged = 1.0 if b.has_next_action is None else b.has_next_action
    penalty = logged * ((a_next - b.next_actions) ** 2).sum(-1)
    target = b.rewards + cfg.gamma * (1.0 - b.terminals) * (q_next - cfg.critic_bc_coef * penalty)
    return target, {"critic_bc": penalty.mean()}


update = td3.make_update(actor_objective, penalised_target)

ALGORITHM = Algorithm(
    name="rebrac",
    config=ReBRACConfig,
    action_kind="continuous",
    init=td3.init,
    update=update,
    act=td3.act,
    export_graph=td3.export_graph,
    q_at=td3.q_at,
    summary="ReBRAC (TD3+BC with actor and critic penalties, LayerNorm critics, deeper nets)",
)
