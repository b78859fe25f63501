"""TD3+BC: TD3 whose actor also regresses on the logged action, with the Q term rescaled so the
two weigh the same on any reward scale; observations normalised by the dataset's statistics."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from tether.algos.continuous import td3
from tether.algos.core import Algorithm, Batch, Metrics


@dataclass(frozen=True)
class TD3BCConfig:  # Fujimoto & Gu 2021, "A Minimalist Approach to Offline RL", Eqs. 3–5
    alpha: float = 2.5  # α in λ = α / mean|Q(s, π(s))| (Eq. 4)
    gamma: float = 0.99
    tau: float = 0.005
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_freq: int = 2
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    hidden: tuple[int, ...] = (256, 256)
    critic_layer_norm: bool = False  # TD3's network option (ReBRAC turns it on)
    normalize_observations: bool = True  # s ← (s − μ) / (σ + 10⁻³) with the dataset's μ, σ (Eq. 5)


def actor_objective(pi_action: jax.Array, q_pi: jax.Array, b: Batch, cfg) -> tuple[jax.Array, Metrics]:
    """π = argmax E[λ Q(s, π(s)) − (π(s) − a)²], λ from the batch and not differentiated (Eq. 3)."""
    q1 = q_pi[0]
    lam = jax.lax.stop_gradient(cfg.alpha / jnp.abs(q1).mean())
    bc = ((pi_action - b.actions) ** 2).mean()  # mean over dimensions too, as the authors' code (α was tuned so)
    return -lam * q1.mean() + bc, {"bc_loss": bc, "lambda": lam}


update = td3.make_update(actor_objective)

ALGORITHM = Algorithm(
    name="td3bc",
    config=TD3BCConfig,
    action_kind="continuous",
    init=td3.init,
    update=update,
    act=td3.act,
    export_graph=td3.export_graph,
    q_at=td3.q_at,
    summary="TD3+BC (TD3 plus a behaviour-cloning term, normalised λ and observations)",
)
