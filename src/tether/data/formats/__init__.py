"""Reading and writing datasets on disk: the format is chosen by the file extension.

Both formats carry the same JSON header (format version, action space, metadata).
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path

from tether.atomic import atomic_open
from tether.data.dataset import Dataset
from tether.data.spaces import ActionSpace, space_from_dict
from tether.errors import DatasetError

FORMAT_VERSION = 1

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


def load(path: str | os.PathLike) -> Dataset:
    """Read a dataset file and validate it; error messages name the file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"no such file: {path}")
    fmt = _format(path)
    try:
        ds = fmt.read(path)
    except OSError as e:
        raise DatasetError(f"cannot read {path}: {e.strerror or e}") from e
    return ds.validate()


def save(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Write a dataset atomically: a crash leaves either the old file or the new one, never half."""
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


def header_json(dataset: Dataset) -> str:
    """The JSON header both formats store next to the arrays."""
    header = {
        "format_version": FORMAT_VERSION,
        "action_space": dataset.action_space.to_dict(),
        "metadata": dataset.metadata,
    }
    try:
        return json.dumps(header)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"metadata of {dataset.origin} cannot be stored as JSON: {e}") from None


def parse_header(raw: str | bytes, origin: str) -> tuple[ActionSpace, dict]:
    """The action space and metadata of a stored header; DatasetError naming origin if unusable."""
    try:
        header = json.loads(raw)
        version = header["format_version"]
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise DatasetError(
                f"{origin} has tether format_version {version!r}; this tether reads up to "
                f"{FORMAT_VERSION}"
            )
        space = space_from_dict(header["action_space"])
        metadata = header["metadata"]
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise DatasetError(
            f"{origin} has an unreadable tether header ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(metadata, dict):
        raise DatasetError(f"{origin} has tether metadata that is not a JSON object")
    return space, metadata
