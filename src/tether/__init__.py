"""tether: offline reinforcement learning from a fixed dataset, with the evidence to trust it."""

__version__ = "0.1.0"

from tether.data import Box, Dataset, DatasetError, Discrete  # noqa: E402
from tether.errors import ConfigError, TetherError  # noqa: E402


def load(name_or_path):
    """A dataset file (.parquet or .npz), validated, or a benchmark dataset by name
    (`tether dataset list`), generated on first use and cached."""
    from tether.envs.suite import load_any

    return load_any(name_or_path)


def train(dataset, algo, config=None, **kwargs):
    """Train an algorithm on a dataset; see tether.train.train for the options."""
    from tether.train import train as _train

    return _train(dataset, algo, config, **kwargs)


def load_run(path):
    """Read a run folder written by train(out=...)."""
    from tether.train import Run

    return Run.load(path)


def evaluate(run, env_id, episodes=10, seed=0):
    """Roll every seed's policy out in a gymnasium environment; see tether.evaluate."""
    from tether.evaluate import evaluate as _evaluate

    return _evaluate(run, env_id, episodes=episodes, seed=seed)


__all__ = [
    "Box",
    "ConfigError",
    "Dataset",
    "DatasetError",
    "Discrete",
    "TetherError",
    "__version__",
    "evaluate",
    "load",
    "load_run",
    "train",
]
