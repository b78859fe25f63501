"""Continuous-action algorithms, one file each; they learn in actions scaled to [−1, 1]
(tether.algos.core.to_unit) and act in the dataset's own units."""
