"""SAC-N and EDAC: SAC with N critics (one stacked, vmapped network) whose minimum is the backup,
so uncertainty across the ensemble, large off the data, penalises unseen actions; EDAC adds a
term that keeps the critics' action-gradients apart, so fewer critics suffice."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from tether.algos.continuous import sac
from tether.algos.core import Algorithm, Batch, Spec
from tether.algos.nets import Critic


@dataclass(frozen=True)
class SACNConfig:  # An et al. 2021, "Uncertainty-Based Offline RL with Diversified Q-Ensemble", Eqs. 2, 6
    num_critics: int = 10  # N (the paper tunes it per dataset, 10 to 500)
    eta: float = 0.0  # η: weight of EDAC's gradient-diversity term; 0 is SAC-N
    gamma: float = 0.99
    tau: float = 0.005
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    alpha_learning_rate: float = 3e-4
    init_alpha: float = 1.0
    target_entropy: float | None = None
    hidden: tuple[int, ...] = (256, 256)
    normalize_observations: bool = False


def diversity_penalty(params, q_data, b: Batch, cfg, spec: Spec, key) -> sac.Penalty:
    """η/(N−1) Σ_{i≠j} cos(∇_a Q_i(s, a), ∇_a Q_j(s, a)) at the logged (s, a), averaged over s (Eq. 6)."""
    if cfg.eta == 0.0:
        return sac.no_penalty(params, q_data, b, cfg, spec, key)
    n = cfg.num_critics
    split = Critic(cfg.hidden, n, split_inputs=True)  # the same parameters, one input slice per member
    obs = jnp.broadcast_to(b.observations, (n,) + b.observations.shape)
    acts = jnp.broadcast_to(b.actions, (n,) + b.actions.shape)
    grads = jax.grad(lambda a: split.apply(params["critic"], obs, a).sum())(acts)  # [N, B, a]
    unit = grads / (jnp.linalg.norm(grads, axis=-1, keepdims=True) + 1e-10)
    cos = jnp.einsum("iba,jba->bij", unit, unit)  # [B, N, N]
    off_diagonal = cos.sum(axis=(1, 2)) - jnp.trace(cos, axis1=1, axis2=2)
    similarity = off_diagonal.mean() / (n - 1)
    penalty = cfg.eta * similarity
    return sac.Penalty(penalty, penalty, {"grad_similarity": similarity})


update = sac.make_update(diversity_penalty)

ALGORITHM = Algorithm(
    name="sacn",
    config=SACNConfig,
    action_kind="continuous",
    init=sac.init,
    update=update,
    act=sac.act,
    export_graph=sac.export_graph,
    q_at=sac.q_at,
    action_dist=sac.action_dist,
    squash="tanh",
    summary="SAC-N (SAC with the minimum of N critics, one vmapped ensemble)",
)
