"""Dataset names: a source of named datasets (the benchmark suite) registers here, and
`load_any` reads a path as a file and asks the sources about anything else.

The data layer knows no source itself, so reading a file never imports one.
"""

from __future__ import annotations

import difflib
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
    path = Path(name_or_path)
    if path.is_file():
        return load_file(name_or_path)
    if path.is_dir():
        raise DatasetError(f"{path} is a folder, not a dataset file (.parquet, .npz, .hdf5){_folder_hint(path)}")
    name = str(name_or_path)
    for source in _SOURCES.values():
        if name in source.names():
            return source.load(name)
    if path.suffix or os.sep in name:  # a path, not a name: the names are no help
        raise DatasetError(f"no such file: {name}")
    raise DatasetError(f"no such file or dataset name {name!r}{close_names(name, names())}")


def close_names(name: str, known: Iterable[str]) -> str:
    """"; did you mean A or B?" for the known names close to a mistyped one, and where the others
    are listed: every name on one line is too many to read."""
    close = difflib.get_close_matches(name, list(known), n=3, cutoff=0.6)
    guess = f"; did you mean {' or '.join(close)}?" if close else ""
    return f"{guess} (`tether dataset list` shows every dataset name)"


def _folder_hint(path: Path) -> str:
    """What the folder looks like it is, where tether knows another command for it."""
    if (path / "config.json").is_file():
        return " (it looks like a run folder: give the dataset it was trained on)"
    if (path / "metadata.json").is_file() or (path / "data" / "metadata.json").is_file():
        return " (it looks like a Minari dataset: `tether dataset import-minari` reads it)"
    if parquet_folder(path):
        return (" (a folder of Parquet files is a streamed dataset, which train, dataset info, validate "
                "and audit read, and tether.stream(PATH); this needs the data in memory)")
    return ""


def parquet_folder(path: Path) -> bool:
    """A folder holding Parquet files: a streamed dataset (tether.data.stream), never loaded whole."""
    return path.is_dir() and any(p.suffix.lower() == ".parquet" and p.is_file() for p in path.iterdir())
