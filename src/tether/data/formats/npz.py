"""NumPy .npz: the Dataset's arrays under their own names, plus the tether header as a string."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import BinaryIO

import numpy as np

from tether.data.formats.checks import flags, numeric
from tether.data.formats.header import header_json, parse_header
from tether.errors import DatasetError

ARRAYS = (
    "observations",
    "actions",
    "rewards",
    "terminals",
    "timeouts",
    "episode_starts",
    "final_observations",
)


def write(ds, file: BinaryIO) -> None:
    arrays = {key: getattr(ds, key) for key in ARRAYS}
    if ds.behavior_probs is not None:
        arrays["behavior_probs"] = ds.behavior_probs
    # Given an open file, np.savez writes there instead of appending ".npz" to a name.
    np.savez(file, **arrays, tether_meta=np.array(header_json(ds)))


def read(path: Path) -> dict:
    """The Dataset's fields stored in an .npz."""
    origin = path.name
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise DatasetError(f"{origin} holds a single .npy array, not a tether .npz")
        with z:
            return _read(z, origin)
    except (ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as e:
        raise DatasetError(f"{origin} is not a readable .npz file: {e}") from None


def _read(z: np.lib.npyio.NpzFile, origin: str) -> dict:
    if "tether_meta" not in z.files:
        raise DatasetError(
            f"{origin} has no 'tether_meta' entry, so its action space is unknown; "
            f"tether reads only .npz files it wrote"
        )
    meta = z["tether_meta"]
    if meta.ndim != 0 or meta.dtype.kind not in "US":
        raise DatasetError(f"{origin} has a 'tether_meta' entry that is not a string")
    space, metadata = parse_header(meta.item(), origin)
    for key in ARRAYS:
        if key not in z.files:
            raise DatasetError(f"{origin} has no array {key!r}")
    # dtypes and flag values are checked here, where the file is known; the rest in validate()
    arrays = {key: numeric(z[key], key, origin) for key in ARRAYS}
    for key in ("terminals", "timeouts"):
        arrays[key] = flags(arrays[key], key, origin)
    return dict(
        **arrays,
        action_space=space,
        behavior_probs=numeric(z["behavior_probs"], "behavior_probs", origin)
        if "behavior_probs" in z.files else None,
        metadata=metadata,
        origin=origin,
    )
