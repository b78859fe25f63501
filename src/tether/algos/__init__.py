"""The algorithms, one file each, found by name."""

from __future__ import annotations

import importlib

from tether.algos.core import Algorithm, Batch, Spec
from tether.errors import ConfigError

_MODULES = {
    "bc": "tether.algos.bc",
    "bcq": "tether.algos.bcq",
    "cql": "tether.algos.cql",
    "dqn": "tether.algos.dqn",
    "iql": "tether.algos.iql",
}


def names() -> list[str]:
    return sorted(_MODULES)


def get(name: str) -> Algorithm:
    """The algorithm called `name`; an unknown name is refused with the list of known ones."""
    if name not in _MODULES:
        raise ConfigError(f"unknown algorithm {name!r}; known: {', '.join(names())}")
    return importlib.import_module(_MODULES[name]).ALGORITHM


__all__ = ["Algorithm", "Batch", "Spec", "get", "names"]
