"""EDAC: SAC-N plus the gradient-diversity term, so that a small ensemble (10 critics) is as
pessimistic off the data as SAC-N's hundreds. The update is tether.algos.continuous.sacn's."""

from __future__ import annotations

from dataclasses import dataclass

from tether.algos.continuous import sac, sacn
from tether.algos.core import Algorithm


@dataclass(frozen=True)
class EDACConfig(sacn.SACNConfig):  # An et al. 2021, "Uncertainty-Based Offline RL with Diversified Q-Ensemble", Eq. 6
    num_critics: int = 10  # N = 10 with η = 1: the paper's MuJoCo setting
    eta: float = 1.0  # η: weight of the gradient-diversity term


ALGORITHM = Algorithm(
    name="edac",
    config=EDACConfig,
    action_kind="continuous",
    init=sac.init,
    update=sacn.update,
    act=sac.act,
    export_graph=sac.export_graph,
    q_at=sac.q_at,
    action_dist=sac.action_dist,
    squash="tanh",
    summary="EDAC (SAC-N plus a penalty keeping the critics' action-gradients diverse)",
)
