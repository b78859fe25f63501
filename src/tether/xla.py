"""JAX's persistent compilation cache for tether's own processes: compiled XLA programs kept on
disk, so a later process running the same algorithm, config and shapes loads them instead of
compiling (seconds per program, and the compiler's memory peak)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

CACHE_ENV = "TETHER_XLA_CACHE"  # a folder, or "off"
CACHE_SIZE = 1024**3  # bytes on disk; the least recently used programs go first
MIN_COMPILE_S = 0.2  # programs that compile faster cost more to write and read than to redo


def use_compilation_cache(folder: str | None = None) -> str | None:
    """Turn the cache on: `folder` (default: $TETHER_XLA_CACHE, else ~/.cache/tether/xla; "off"
    for none). The `tether` command and each Ray worker call this; in Python it is yours to call.
    A cache JAX was already given (JAX_COMPILATION_CACHE_DIR, or jax.config) is left as it is.
    Before JAX is imported it goes through JAX's environment variables, so the command's start
    stays free of JAX. Returns the folder in use, or None."""
    jax = sys.modules.get("jax")
    given = jax.config.jax_compilation_cache_dir if jax is not None else os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if given:
        return given
    folder = folder or os.environ.get(CACHE_ENV) or str(Path.home() / ".cache" / "tether" / "xla")
    if folder == "off":
        return None
    if jax is None:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
        os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(CACHE_SIZE))
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(MIN_COMPILE_S))
    else:
        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_compilation_cache_max_size", CACHE_SIZE)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return folder
