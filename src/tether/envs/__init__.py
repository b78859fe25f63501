"""Environments: the lesson's two-state MDP, exact tabular solvers, ICU-Sepsis, the benchmark
suites, and data collection."""
