"""What the weight-based estimators read, computed once per (policy, dataset): the policy's
probabilities at the logged states, the behaviour's, and the cumulative importance weights."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tether.data.dataset import Dataset
from tether.ope.behavior import Behavior, TabularStates, behavior_of, overlap, tabular_states
from tether.ope.core import Episodes, Policy, check_policy, dataset_gamma, episodes_of, policy_probs

MAX_UNSUPPORTED = 0.01  # policy mass on never-logged actions above which models cannot be trusted


@dataclass
class Inputs:
    dataset: Dataset
    gamma: float
    episodes: Episodes
    pi: np.ndarray  # [N, n] π(·|s_i)
    behavior: Behavior
    ratios: np.ndarray  # [N] π(a_i|s_i) / π_b(a_i|s_i)
    weights: np.ndarray  # [E, T] cumulative weights w_{0:t}
    overlap: dict
    tab: TabularStates | None

    @property
    def trajectory_weights(self) -> np.ndarray:
        return self.weights[:, -1]

    @property
    def previous_weights(self) -> np.ndarray:
        """w_{0:t−1}, with w_{0:−1} = 1."""
        return np.concatenate([np.ones((self.weights.shape[0], 1)), self.weights[:, :-1]], axis=1)

    def overflow(self) -> str | None:
        """Why the weights cannot be used at all (a product of ratios beyond float64), or None."""
        bad = ~np.isfinite(self.weights)
        if bad.any():
            e = int(np.flatnonzero(bad.any(axis=1))[0])
            return (f"importance weights overflow float64 in {int(bad.any(axis=1).sum())} episodes "
                    f"(first: episode {e}): products of hundreds of ratios above 1; the policy and "
                    "the behaviour differ too much over these episodes for importance sampling")
        return None

    def support_problem(self) -> str | None:
        """Why models of Q cannot be trusted for this policy on this data, or None."""
        o = self.overlap
        if o.get("checked") and o["unsupported_mass"] > MAX_UNSUPPORTED:
            model = {"counts": "never took in that state",
                     "bc": f"takes with estimated probability below {o['min_prob']:g} (BC model)"}[o["model"]]
            return (f"the policy puts {100 * o['unsupported_mass']:.1f}% of its choices at the logged "
                    f"states on actions the behaviour {model} "
                    f"({o['unsupported_rows']} of {o['rows']} steps): the data cannot price them")
        return None

    def warnings(self) -> list[str]:
        out = list(self.behavior.warnings)
        problem = self.support_problem()
        if problem:
            out.append(problem)
        return out


def prepare(policy: Policy, dataset: Dataset, *, gamma: float | None = None,
            behavior: Behavior | str = "auto", seed: int = 0) -> Inputs:
    check_policy(policy, dataset)
    g = dataset_gamma(dataset, gamma)
    tab = tabular_states(dataset)
    b = behavior if isinstance(behavior, Behavior) else behavior_of(dataset, behavior, seed=seed, tab=tab)
    pi = policy_probs(policy, dataset.observations, dataset.origin)
    ratios = pi[np.arange(dataset.num_steps), dataset.actions] / b.logged
    ep = episodes_of(dataset, g)
    return Inputs(dataset, g, ep, pi, b, ratios, ep.cumulative(ratios), overlap(pi, b), tab)
