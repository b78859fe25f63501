"""Off-policy evaluation: estimate a policy's value from logged data alone, with intervals, and
a gate that recommends a policy only when the evidence supports it. Discrete and continuous
actions (continuous: FQE of the deterministic policy, IS/DR of its stated Gaussian smoothing, or
every estimator of a stochastic actor's own distribution)."""

from tether.ope.behavior import Behavior, behavior_of
from tether.ope.continuous import DEFAULT_SMOOTHING, DeterministicPolicy, GaussianPolicy
from tether.ope.core import (
    DEFAULT_BOOTSTRAP,
    DEFAULT_CONFIDENCE,
    ContinuousRunPolicy,
    Estimate,
    FunctionPolicy,
    OPEError,
    Policy,
    RunPolicy,
    StochasticRunPolicy,
    TabularPolicy,
    behavior_value,
    effective_sample_size,
    run_policies,
)
from tether.ope.evaluate import METHODS, Evaluation, estimate, evaluate
from tether.ope.gate import Recommendation, decide, recommend

__all__ = [
    "DEFAULT_BOOTSTRAP",
    "DEFAULT_CONFIDENCE",
    "DEFAULT_SMOOTHING",
    "METHODS",
    "Behavior",
    "ContinuousRunPolicy",
    "DeterministicPolicy",
    "Estimate",
    "Evaluation",
    "FunctionPolicy",
    "GaussianPolicy",
    "OPEError",
    "Policy",
    "Recommendation",
    "RunPolicy",
    "StochasticRunPolicy",
    "TabularPolicy",
    "behavior_of",
    "behavior_value",
    "decide",
    "effective_sample_size",
    "estimate",
    "evaluate",
    "recommend",
    "run_policies",
]
