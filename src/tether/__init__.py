"""tether: offline reinforcement learning from a fixed dataset, with the evidence to trust it."""

from tether._version import __version__
from tether.data import Box, Dataset, DatasetError, Discrete, registry
from tether.errors import ConfigError, TetherError


def _suite():
    # imported when a name is asked about, so that loading a file never imports the suite
    from tether.envs import suite

    return suite


registry.register("tether.envs.suite", names=lambda: _suite().names(),
                  load=lambda name: _suite().load(name))


def load(name_or_path):
    """A dataset file (.parquet, .npz, D4RL .hdf5), validated, or a benchmark dataset by name
    (`tether dataset list`), generated on first use and cached."""
    return registry.load_any(name_or_path)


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
