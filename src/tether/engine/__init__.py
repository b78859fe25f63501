"""The training engine: one dataset on the device, batches sampled inside jit, lax.scan over chunks
of updates, vmap over seeds, atomic checkpoints and bit-identical resume. Knows no algorithm."""

from tether.engine.device import DeviceData, chunk_runner, init_keys, init_states, per_seed
from tether.engine.folder import RunFolder
from tether.engine.record import DatasetRef, RunConfig, Settings
from tether.engine.run import Policy, Run, load_run, metric_lines, progress_bar, train

__all__ = ["DatasetRef", "DeviceData", "Policy", "Run", "RunConfig", "RunFolder", "Settings",
           "chunk_runner", "init_keys", "init_states", "load_run", "metric_lines", "per_seed", "progress_bar", "train"]
