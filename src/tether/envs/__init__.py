"""Environments: the lesson's two-state MDP, exact tabular solvers, and data collection."""
