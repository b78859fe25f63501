"""Dataset files on disk (.parquet, .npz; D4RL .hdf5 read only): the format is chosen by the
file extension.

A format reads a file into the Dataset's fields and writes a Dataset's arrays; it never builds
a Dataset itself, so tether.data.dataset can load and save through it without a cycle. The
importers of other people's data (table, sql, minari) build Datasets and sit above it.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

from tether.atomic import atomic_open
from tether.errors import DatasetError

# Imported on first use so that reading an .npz never pays for importing pyarrow.
_MODULES = {".parquet": "tether.data.formats.parquet", ".npz": "tether.data.formats.npz",
            ".hdf5": "tether.data.formats.d4rl", ".h5": "tether.data.formats.d4rl"}


def _format(path: Path):
    ext = path.suffix.lower()
    if ext not in _MODULES:
        supported = ", ".join(_MODULES)
        raise DatasetError(
            f"unknown dataset format {ext or '(no extension)'!r} for {path.name}; "
            f"supported: {supported}"
        )
    return importlib.import_module(_MODULES[ext])


def read(path: str | os.PathLike) -> dict:
    """The fields of the Dataset stored in a file (Dataset(**fields)), unvalidated; errors name
    the file. tether.data.load_file is the validated Dataset."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"no such file: {path}")
    fmt = _format(path)
    try:
        return fmt.read(path)
    except OSError as e:
        raise DatasetError(f"cannot read {path}: {e.strerror or e}") from e


def save(dataset, path: str | os.PathLike) -> Path:
    """Write a Dataset atomically: a crash leaves either the old file or the new one, never half."""
    path = Path(path)
    fmt = _format(path)
    if not hasattr(fmt, "write"):
        raise DatasetError(f"tether reads {path.suffix} files (D4RL HDF5) but does not write them; "
                           f"save {path.name} as .parquet or .npz")
    # A file that load() would refuse is not worth writing.
    dataset.validate()
    try:
        with atomic_open(path) as f:
            fmt.write(dataset, f)
    except OSError as e:
        raise DatasetError(f"cannot write {path}: {e.strerror or e}") from e
    return path
