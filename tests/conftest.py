"""Shared fixtures for the test suite."""

import os
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from tether.data import Box, Dataset, Discrete

sys.path.insert(0, str(Path(__file__).parent))  # tests/helpers.py, for every test folder

# The fast tier's networks are tiny, so XLA's optimisation passes cost more than they save: off,
# compiles take about half the time. tests/test_golden.py checks that losses and outputs stay
# within 1e-5 of the values recorded with the passes on (benchmarks always run with them on).
jax.config.update("jax_disable_most_optimizations", True)

# About 60 % of the fast tier's time is XLA compiling; compiled programs are kept on disk between
# runs (a program compiled before is loaded, a changed one compiles anew). A fresh machine starts
# with an empty cache. TETHER_TEST_XLA_CACHE=off disables it, or names another folder.
_cache = os.environ.get("TETHER_TEST_XLA_CACHE", str(Path.home() / ".cache" / "tether" / "xla-tests"))
# The commands that tests start as processes use the same folder (tether.xla.use_compilation_cache).
os.environ["TETHER_XLA_CACHE"] = _cache
if _cache != "off":
    jax.config.update("jax_compilation_cache_dir", _cache)
    # programs that compile in under 50 ms (single eager operations) cost more to write than to redo
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.05)
    jax.config.update("jax_compilation_cache_max_size", 2 * 1024**3)  # least recently used go first


@pytest.fixture(autouse=True, scope="session")
def _dataset_cache(tmp_path_factory):
    """Benchmark datasets that tests generate go to a temporary cache, never ~/.cache (CI starts
    from an empty one, and a test must not depend on what a person has cached)."""
    patch = pytest.MonkeyPatch()
    patch.setenv("TETHER_DATA_DIR", str(tmp_path_factory.mktemp("tether-datasets")))
    yield
    patch.undo()


# ---------------------------------------------------------------- tiny datasets (tests/data)


@pytest.fixture
def tiny_discrete() -> Dataset:
    """7 steps, 3 episodes: rows 0-2 end terminal, 3-4 end by timeout, 5-6 are cut by the log."""
    obs = np.arange(14, dtype=np.float32).reshape(7, 2)
    nxt = np.concatenate([obs[1:], [[0, 0]]]).astype(np.float32)
    nxt[[2, 4, 6]] = [[100, 101], [102, 103], [104, 105]]
    return Dataset.from_transitions(
        observations=obs,
        actions=[0, 1, 2, 1, 1, 0, 1],
        rewards=[1.0, 0.0, 2.0, -1.0, 0.5, 0.0, 3.0],
        next_observations=nxt,
        terminals=[0, 0, 1, 0, 0, 0, 0],
        timeouts=[0, 0, 0, 0, 1, 0, 0],
        action_space=Discrete(3),
        behavior_probs=[0.5, 0.25, 1.0, 0.5, 0.5, 0.75, 0.125],
        metadata={"source": "synthetic", "gamma": 0.99, "nested": {"a": [1, 2.5, {"b": None}]}},
        origin="tiny.parquet",
    )


@pytest.fixture
def tiny_continuous() -> Dataset:
    """5 steps, 2 episodes of a 2-d Box in [-1, 1] x [-1, 2]: rows 0-2 terminal, 3-4 timeout."""
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    nxt = np.concatenate([obs[1:], [[0, 0, 0]]]).astype(np.float32)
    nxt[[2, 4]] = [[7, 8, 9], [-7, -8, -9]]
    return Dataset.from_transitions(
        observations=obs,
        actions=[[-1, 0], [0.5, 2], [1, -1], [0, 1], [-0.5, 0.5]],
        rewards=[0.25, -0.5, 1.0, 2.0, 0.0],
        next_observations=nxt,
        terminals=[0, 0, 1, 0, 0],
        timeouts=[0, 0, 0, 0, 1],
        action_space=Box(low=(-1.0, -1.0), high=(1.0, 2.0)),
        metadata={"env_id": "Tiny-v0", "description": "two episodes"},
        origin="tiny.npz",
    )
