"""Host arrays the CPU backend can take as they are.

XLA's CPU client uses a NumPy array's own buffer for `jax.device_put` when its data start on a
64-byte boundary, and copies it otherwise (NumPy's large arrays start 16 bytes into a page). The
Parquet reader allocates its columns here, so the dataset a training run reads is held once, by
the Dataset and the device alike, instead of being copied onto the device beside it.
"""

from __future__ import annotations

import numpy as np

ALIGN = 64  # bytes: the alignment at which the CPU client aliases a host buffer


def empty(shape: int | tuple[int, ...], dtype) -> np.ndarray:
    """An uninitialised C-contiguous array whose data start on an ALIGN-byte boundary."""
    dtype = np.dtype(dtype)
    shape = (int(shape),) if np.ndim(shape) == 0 else tuple(int(n) for n in shape)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = np.empty(nbytes + ALIGN, np.uint8)
    start = -raw.ctypes.data % ALIGN
    return raw[start:start + nbytes].view(dtype).reshape(shape)


def aligned(a: np.ndarray) -> bool:
    """Whether the CPU client can take `a` without a copy: C-contiguous from an ALIGN-byte boundary
    (an empty array has nothing to copy)."""
    return a.size == 0 or (a.flags.c_contiguous and a.ctypes.data % ALIGN == 0)


def as_aligned(a: np.ndarray, dtype=None) -> np.ndarray:
    """`a` as `dtype` (its own by default): `a` itself where it already is that and aligned, else
    an aligned copy."""
    dtype = a.dtype if dtype is None else np.dtype(dtype)
    if a.dtype == dtype and aligned(a):
        return a
    out = empty(a.shape, dtype)
    out[...] = a
    return out
