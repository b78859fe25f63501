"""tether: offline reinforcement learning from a fixed dataset, with the evidence to trust it.

    data = tether.load("cartpole-medium-v0")               # a file, or a benchmark set by name
    run = tether.train(data, tether.algos.IQL(expectile=0.8), steps=2_000, seeds=3)
    rec = tether.recommend([run, tether.train(data, "bc", steps=2_000)], data)
    rec.policy.export("policy.onnx")                        # when the gate says deploy

The training and evaluation parts (JAX) are imported on first use: `import tether` and reading a
dataset file need only NumPy and pyarrow.
"""

from __future__ import annotations

import importlib

from tether._version import __version__
from tether.data import Box, Dataset, DatasetError, Discrete, registry
from tether.domains import STREAM_BLOCK_ROWS, STREAM_WINDOW_ROWS
from tether.errors import ConfigError, TetherError


def _suite():
    # imported when a name is asked about, so that loading a file never imports the suite
    from tether.envs import suite

    return suite


registry.register("tether.envs.suite", names=lambda: _suite().names(),
                  load=lambda name: _suite().load_named(name))


def load(name_or_path):
    """A dataset file (.parquet, .npz, D4RL .hdf5), validated, or a benchmark dataset by name
    (`tether dataset list`), generated on first use and cached."""
    return registry.load_any(name_or_path)


def stream(path, window: int = STREAM_WINDOW_ROWS, block: int = STREAM_BLOCK_ROWS):
    """A dataset larger than memory: a folder of tether Parquet files (or one large file), read a
    row group at a time; `tether.train` takes it like a Dataset, keeping `window` steps of it on
    the device and replacing `block` of them after every chunk (docs/streaming.md)."""
    from tether.data.stream import open_stream

    return open_stream(path, window, block)


# name → (module, attribute): the face's functions, each imported where it lives on first use
_LAZY = {
    "train": ("tether.engine", "train"),
    "load_run": ("tether.engine", "load_run"),
    "Run": ("tether.engine", "Run"),
    "RunConfig": ("tether.engine", "RunConfig"),
    "Policy": ("tether.engine", "Policy"),
    "evaluate": ("tether.rollouts", "evaluate"),
    "recommend": ("tether.ope.commands", "run_recommend"),
    "fit": ("tether.pipeline", "fit"),
    "finetune": ("tether.finetune", "finetune"),
}
_MODULES = ("algos", "ope")  # subpackages reachable as tether.algos, tether.ope


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    if name in _MODULES:
        return importlib.import_module(f"tether.{name}")
    raise AttributeError(f"module 'tether' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_LAZY, *_MODULES])


__all__ = [
    "Box",
    "ConfigError",
    "Dataset",
    "DatasetError",
    "Discrete",
    "Policy",
    "Run",
    "RunConfig",
    "TetherError",
    "__version__",
    "algos",
    "evaluate",
    "finetune",
    "fit",
    "load",
    "load_run",
    "ope",
    "recommend",
    "stream",
    "train",
]
