"""Checks of arrays read from files before tether converts them: numbers where numbers belong,
one row per step, and flags (terminals, timeouts) that are 0 or 1 — a cast would turn a string
into a crash and a 0.5 into True."""

from __future__ import annotations

import numpy as np

from tether.errors import DatasetError

_KINDS = {"U": "strings", "S": "byte strings", "O": "Python objects", "V": "records",
          "c": "complex numbers", "M": "dates", "m": "time spans"}


def numeric(a: np.ndarray, field: str, origin: str) -> np.ndarray:
    """`a` when it holds numbers (booleans, integers, floats) in at least one dimension, one row
    per step; else a DatasetError naming the file and the field."""
    a = np.asarray(a)
    if a.dtype.kind not in "biuf":
        what = _KINDS.get(a.dtype.kind, f"values of dtype {a.dtype}")
        raise DatasetError(f"{field} holds {what} (dtype {a.dtype}), not numbers, in {origin}")
    if a.ndim == 0:
        raise DatasetError(f"{field} is a single value, not one row per step, in {origin}")
    return a


def flags(a: np.ndarray, field: str, origin: str) -> np.ndarray:
    """A one-dimensional true/false array as booleans: booleans, or numbers that are all 0 or 1;
    any other value is a DatasetError naming the file, the field and the first bad row."""
    a = numeric(a, field, origin)
    if a.ndim != 1:
        raise DatasetError(f"{field} has shape {a.shape}, expected one flag per row in {origin}")
    if a.dtype.kind == "b":
        return a
    bad = np.flatnonzero((a != 0) & (a != 1))  # NaN is neither
    if len(bad):
        r = int(bad[0])
        raise DatasetError(f"{field} is {a[r].item()!r} at row {r} ({len(bad)} rows are neither 0 nor "
                           f"1); a flag must be 0 or 1 (or true/false) in {origin}")
    return a == 1
