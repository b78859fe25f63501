"""What the weight-based estimators read, computed once per (policy, dataset): the policy's
probabilities at the logged states, the behaviour's, and the cumulative importance weights
(for continuous actions, ratios of densities formed in log space)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tether.data.dataset import Dataset
from tether.ope import continuous as c
from tether.ope.behavior import (
    Behavior,
    TabularStates,
    behavior_of,
    continuous_overlap,
    overlap,
    tabular_states,
)
from tether.ope.core import Episodes, Policy, check_policy, dataset_gamma, episodes_of, policy_probs

NEAR_ZERO_Z = c.NEAR_ZERO_Z
MAX_UNSUPPORTED = 0.01  # policy mass on never-logged actions above which models cannot be trusted


@dataclass
class Inputs:
    dataset: Dataset
    gamma: float
    episodes: Episodes
    pi: np.ndarray | None  # [N, n] π(·|s_i); None for continuous actions
    behavior: Behavior
    ratios: np.ndarray  # [N] π(a_i|s_i) / π_b(a_i|s_i)
    weights: np.ndarray  # [E, T] cumulative weights w_{0:t}
    overlap: dict
    tab: TabularStates | None
    density_problem: str | None = None  # why no weights exist at all (a deterministic policy)
    policy_words: str | None = None  # continuous: which policy each estimator evaluates
    log_ratios: np.ndarray | None = None  # [N] continuous: log π(a_i|s_i) − log π_b(a_i|s_i)

    def vanished(self) -> str:
        """Why every weight is 0, in words fit for the kind of actions."""
        if self.log_ratios is None:
            return "contains an action the policy never takes, so every trajectory weight is 0"
        log_w = np.bincount(np.repeat(np.arange(self.episodes.num_episodes), self.dataset.episode_lengths),
                            weights=self.log_ratios)
        return (f"has a trajectory weight that underflows to 0 (log-weights {log_w.min():.4g} to "
                f"{log_w.max():.4g}): the policy's density at the logged actions is far below the "
                "behaviour's over whole episodes, too far for importance sampling")

    @property
    def trajectory_weights(self) -> np.ndarray:
        return self.weights[:, -1]

    @property
    def previous_weights(self) -> np.ndarray:
        """w_{0:t−1}, with w_{0:−1} = 1."""
        return np.concatenate([np.ones((self.weights.shape[0], 1)), self.weights[:, :-1]], axis=1)

    def overflow(self) -> str | None:
        """Why the weights cannot be used at all (a product of ratios beyond float64, or a policy
        without a density), or None."""
        if self.density_problem:
            return self.density_problem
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
                     "bc": f"takes with estimated probability below {o['min_prob']:g} (BC model)",
                     "gaussian": f"takes with tail probability below {o['min_prob']:g} (beyond "
                                 f"{NEAR_ZERO_Z:.2f} σ of the fitted Gaussian behaviour's mean)"}[o["model"]]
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
    if not dataset.discrete:
        return prepare_continuous(policy, dataset, g, behavior, seed)
    tab = tabular_states(dataset)
    b = behavior if isinstance(behavior, Behavior) else behavior_of(dataset, behavior, seed=seed, tab=tab)
    pi = policy_probs(policy, dataset.observations, dataset.origin)
    ratios = pi[np.arange(dataset.num_steps), dataset.actions] / b.logged
    ep = episodes_of(dataset, g)
    return Inputs(dataset, g, ep, pi, b, ratios, ep.cumulative(ratios), overlap(pi, b), tab)


def prepare_continuous(policy: Policy, dataset: Dataset, gamma: float, behavior: Behavior | str,
                       seed: int) -> Inputs:
    """Log-density ratios log π(a_i|s_i) − log π_b(a_i|s_i) of the policy's clipped or tanh-squashed
    Gaussian (its own, or the smoothing of a deterministic policy) against the behaviour's, and the overlap of
    the actions FQE backs up with the fitted behaviour."""
    b = behavior if isinstance(behavior, Behavior) else behavior_of(dataset, behavior, seed=seed)
    space = dataset.action_space
    obs = dataset.observations
    mean_u, std_u = c.density_stats(policy, obs)
    ep = episodes_of(dataset, gamma)
    problem = None
    if not np.all(std_u > 0):
        problem = ("the policy is deterministic here (smoothing 0): it has no density at the logged "
                   "actions, so no importance weight exists; give it a Gaussian smoothing σ > 0 "
                   "(--smoothing) to evaluate that instead")
        log_ratios = np.zeros(dataset.num_steps)
    else:
        a_u = c.to_unit(dataset.actions, space)
        log_pi = c.log_density(mean_u, std_u, a_u, space, b.atoms, c.squash_of(policy))
        log_ratios = log_pi - b.log_logged
    fqe_mean, fqe_std = c.fqe_action_stats(policy, obs)
    rng = np.random.default_rng(seed + 15_485_863)
    ov = continuous_overlap(c.sample_unit(fqe_mean, fqe_std, c.SAMPLES, rng, c.squash_of(policy)), b)
    with np.errstate(over="ignore"):
        ratios = np.exp(log_ratios)
    words = policy.describe() if hasattr(policy, "describe") else None
    return Inputs(dataset, gamma, ep, None, b, ratios, ep.cumulative_log(log_ratios), ov, None,
                  density_problem=problem, policy_words=words, log_ratios=None if problem else log_ratios)
