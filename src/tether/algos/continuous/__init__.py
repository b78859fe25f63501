"""Continuous-action algorithms, one file each. They learn and act in actions scaled to [−1, 1]
(tether.algos.core.prepare maps each batch there; Algorithm.greedy maps actions back)."""
