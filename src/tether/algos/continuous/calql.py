"""Cal-QL: CQL whose conservative penalty stops pushing the critic down at the value of the
policy that logged the data. Each row's Monte-Carlo return (Batch.mc_returns) is that reference
value; where the learned policy's actions score below it, the penalty sees the reference instead.
The offline critic is then a lower bound that is calibrated (no lower than the data's own
returns), so online fine-tuning starts without the early collapse that CQL's overly low values
cause. The update is tether.algos.continuous.cql's with that floor."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from tether.algos.continuous import cql, sac
from tether.algos.core import Batch, Spec


@dataclass(frozen=True)
class CalQLConfig(cql.CQLConfig):  # Nakamoto et al. 2023, "Cal-QL: Calibrated Offline RL Pre-Training for Efficient Online Fine-Tuning", Eq. 5.1
    pass  # CQL's options and defaults (α = 5, N = 10, importance sampling): the authors' code's


def calibrated_penalty(params, q_data, b: Batch, cfg: CalQLConfig, spec: Spec, key) -> sac.Penalty:
    """CQL's penalty with the policy's sampled Q values floored at the row's Monte-Carlo return:
    α Σ_i E_s[τ·logsumexp(max(Q_i(s, a), V^μ(s))/τ) − Q_i(s, a_data)] (Eq. 5.1)."""
    return cql.conservative_penalty(params, q_data, b, cfg, spec, key, floor=b.mc_returns)


init = cql.init  # SAC's parts and CQL's log α′
update = sac.make_update(calibrated_penalty, entropy_backup=False, actor=cql.behaviour_cloning_start,
                         extras=cql.lagrange_multiplier)

# CQL's algorithm in all else: its acting, exploring, Q and export are the same networks'
ALGORITHM = dataclasses.replace(
    cql.ALGORITHM, name="calql", config=CalQLConfig, init=init, update=update, mc_returns=True,
    summary="Cal-QL (CQL whose penalty stops at the data's Monte-Carlo returns, for online fine-tuning)")
