"""Dataset names: a source of named datasets (the benchmark suite) registers here, and
`load_any` reads a path as a file and asks the sources about anything else.

The data layer knows no source itself, so reading a file never imports one.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from tether.data.dataset import Dataset, load_file
from tether.errors import DatasetError


@dataclass(frozen=True)
class Source:
    label: str
    names: Callable[[], Iterable[str]]  # the names it knows, asked each time (cheap, no loading)
    load: Callable[[str], Dataset]  # the dataset of one of them


_SOURCES: dict[str, Source] = {}


def register(label: str, names: Callable[[], Iterable[str]], load: Callable[[str], Dataset]) -> None:
    """Make `names()` loadable by name with `load(name)`; registering a label again replaces it."""
    _SOURCES[label] = Source(label, names, load)


def names() -> list[str]:
    """Every registered name, in registration order."""
    return [n for source in _SOURCES.values() for n in source.names()]


def load_any(name_or_path: str | os.PathLike) -> Dataset:
    """An existing file (.parquet, .npz, .hdf5) by path, else a registered dataset by name."""
    if Path(name_or_path).is_file():
        return load_file(name_or_path)
    name = str(name_or_path)
    for source in _SOURCES.values():
        if name in source.names():
            return source.load(name)
    raise DatasetError(f"no such file or dataset name {name!r}; known dataset names: "
                       f"{', '.join(names())}")
