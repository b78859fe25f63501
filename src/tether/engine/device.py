"""The device side of training: the dataset resident once, batches sampled inside jit, chunks of
updates as one lax.scan, seeds vmapped. Compiled once per (algorithm, config, spec)."""

from __future__ import annotations

from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tether.algos.core import Algorithm, Batch, Spec
from tether.data import host
from tether.data.dataset import Dataset
from tether.engine.record import Settings


class DeviceData(NamedTuple):
    """The dataset as the device holds it: observations once, next observations by index."""

    observations: jax.Array  # [N + E, obs_dim]: every step's observation, then each final one
    actions: jax.Array
    rewards: jax.Array
    terminals: jax.Array  # float32
    next_index: jax.Array  # int32 [N] into observations
    mc_returns: jax.Array | None = None  # float32 [N], for an algorithm that reads them (with_returns)

    @classmethod
    def from_dataset(cls, ds: Dataset) -> DeviceData:
        """The dataset on the device, once per Dataset on the CPU backend. There the device's
        buffers are host memory, and an array aligned as tether.data.host makes it (the Parquet
        reader's) becomes the device buffer itself, with no copy. The Dataset's observations,
        final observations, continuous actions and rewards then become read-only views of the
        device's buffers (one copy of the data in memory, not two), and every later run on the
        same Dataset reuses them. An array the device took as its buffer is made read-only, so
        that no reference a caller kept can change the data under it."""
        cached = getattr(ds, _CACHE, None)
        if cached is not None and all(a is b for a, b in zip(cached[0], _arrays(ds), strict=True)):
            return cached[1]
        cpu = jax.default_backend() == "cpu"
        # device_put, not jnp.asarray: on the CPU backend asarray's transfer copies even an
        # aligned array, and peaked at twice the array (650 MB above the host copy for 325 MB)
        cast = host.as_aligned if cpu else np.asarray
        data = cls(*(jax.device_put(a) for a in (
            _with_finals(ds), cast(ds.actions, np.int32 if ds.discrete else np.float32), ds.rewards,
            cast(ds.terminals, np.float32), cast(ds.next_index, np.int32))))
        if cpu:
            n = ds.num_steps
            shared = ((ds.observations, data.observations), (ds.final_observations, data.observations),
                      (ds.actions, data.actions), (ds.rewards, data.rewards))
            for held, device in shared:  # a caller's reference to an array the device now uses
                if np.may_share_memory(held, np.asarray(device)):
                    held.flags.writeable = False
            joint = np.asarray(data.observations)  # zero-copy on CPU: the device buffer itself
            ds.observations, ds.final_observations = joint[:n], joint[n:]
            if not ds.discrete:
                ds.actions = np.asarray(data.actions)
            ds.rewards = np.asarray(data.rewards)
            setattr(ds, _CACHE, (_arrays(ds), data))
        return data

    def with_returns(self, ds: Dataset, gamma: float) -> DeviceData:
        """These data with each row's Monte-Carlo return at `gamma` (Dataset.returns_to_go), which
        every batch then carries (Batch.mc_returns): what Cal-QL's calibration reads."""
        return self._replace(mc_returns=jax.device_put(ds.returns_to_go(gamma).astype(np.float32)))

    def sample(self, key: jax.Array, batch_size: int) -> Batch:
        n = self.next_index.shape[0]
        idx = jax.random.randint(key, (batch_size,), 0, n)
        nxt = self.next_index[idx]
        # The next action is the next row's, by the same index as the next observation: within an
        # episode next_index is i + 1 < N; after an episode's last step it points past the steps
        # (into the final observations), and no action was logged there. That row's next action
        # is the row's own (any valid index would do) with has_next_action 0: after a terminal
        # the backup is masked by (1 − d) anyway, and after a timeout or an unfinished log the
        # target must not be pulled towards an action nobody took, so a penalty on it is off.
        has_next = nxt < n
        return Batch(
            observations=self.observations[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            next_observations=self.observations[nxt],
            terminals=self.terminals[idx],
            next_actions=self.actions[jnp.where(has_next, nxt, idx)],
            has_next_action=has_next.astype(jnp.float32),
            mc_returns=None if self.mc_returns is None else self.mc_returns[idx],
        )


def release_freed_heap() -> None:
    """Give the C heap's free pages back to the OS (glibc's malloc_trim; elsewhere nothing): XLA's
    compiler frees what it used, and glibc keeps it. After a run's first chunk, on IQL 256×256
    that was 227 MB of a 747 MB process."""
    import ctypes

    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return
    trim(0)


_CACHE = "_device_data"  # the attribute of a Dataset holding (the arrays it was built from, DeviceData)


def _arrays(ds: Dataset) -> tuple:
    """The arrays a DeviceData is built from: a Dataset whose arrays were replaced is built anew."""
    return (ds.observations, ds.final_observations, ds.actions, ds.rewards, ds.terminals, ds.episode_starts)


def _with_finals(ds: Dataset) -> np.ndarray:
    """[N + E, d]: every step's observation, then each episode's final one; a view of the
    Dataset's own buffer where its observations and final observations are the two halves of one
    array (as the Parquet reader gives them), else a concatenation."""
    obs, fin = ds.observations, ds.final_observations
    if (obs.base is not None and fin.base is obs.base and obs.ndim == fin.ndim == 2
            and obs.shape[1] == fin.shape[1] and obs.dtype == fin.dtype
            and obs.flags.c_contiguous and fin.flags.c_contiguous
            and fin.ctypes.data == obs.ctypes.data + obs.nbytes):
        # one buffer: obs runs straight into fin, so the rows past obs's end are fin's
        return np.lib.stride_tricks.as_strided(obs, (len(obs) + len(fin), obs.shape[1]), obs.strides,
                                               writeable=False)
    return np.concatenate([obs, fin])


@lru_cache(maxsize=64)
def chunk_runner(algorithm: Algorithm, cfg, spec: Spec, batch_size: int, data_axis: int | None = None,
                 prepared: bool = False):
    """A jitted function running `length` updates for every seed at once.

    `data` is anything with `sample(key, batch_size) -> Batch`: one dataset shared by the seeds
    (data_axis None), or one per seed stacked on axis 0 (the online replay buffers). Each batch
    goes through Algorithm.step, which prepares it (tether.algos.core.prepare); with `prepared`
    the data already hold what the update sees and go to Algorithm.update as they are (the OPE
    models normalise and map their data once, on the host). One function per (algorithm, config,
    spec, batch size), so that runs alike (seeds, resumes, candidates) compile once per data
    shape: a fresh jax.jit compiles again at every call.
    """
    update = algorithm.update if prepared else algorithm.step

    def one_seed(carry, data, length: int):
        def body(c, _):
            state, key = c
            key, sub = jax.random.split(key)
            state, m = update(state, data.sample(sub, batch_size), cfg, spec)
            return (state, key), m

        carry, ms = jax.lax.scan(body, carry, None, length=length)
        return carry, jax.tree.map(jnp.mean, ms)

    def all_seeds(carry, data, length: int):
        # One seed runs unbatched: vmap over an axis of 1 made IQL's update 15–25 % dearer in CPU
        # time here (a batch dimension on every matmul), and a lax.cond whose predicate vmap
        # batches becomes a select that runs both branches. The same math either way.
        if jax.tree.leaves(carry)[0].shape[0] == 1 and data_axis in (None, 0):
            one = jax.tree.map(lambda x: x[0], carry)
            data = data if data_axis is None else jax.tree.map(lambda x: x[0], data)
            return jax.tree.map(lambda x: x[None], one_seed(one, data, length))
        return jax.vmap(one_seed, in_axes=(0, data_axis, None))(carry, data, length)

    run = jax.jit(all_seeds, static_argnums=2, donate_argnums=0)
    return lambda carry, data, length: run(carry, data, length)


def init_states(algorithm: Algorithm, spec: Spec, cfg, settings: Settings, keep_program: bool = True):
    """Every seed's initial state, stacked on a leading axis; `keep_program` False drops the
    compiled initialiser from memory once it ran (a later run of the same algorithm, config and
    spec compiles it, or loads it from the compilation cache, again)."""
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), 0) for s in settings.seed_values])
    initializer = _initializer(algorithm, spec, cfg)
    states = initializer(keys)
    if not keep_program:
        jax.block_until_ready(states)
        initializer.clear_cache()
    return states


@lru_cache(maxsize=64)
def _initializer(algorithm: Algorithm, spec: Spec, cfg):
    return jax.jit(jax.vmap(lambda k: algorithm.init(k, spec, cfg)))


def init_keys(settings: Settings) -> jax.Array:
    """Every seed's sampling key, stacked."""
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), 1) for s in settings.seed_values])


@partial(jax.jit, static_argnums=(0, 1, 2))
def _per_seed_apply(fn, config, spec, state, obs):
    axis = 0 if obs.ndim == 3 else None
    return jax.vmap(lambda s, o: fn(s, o, config, spec), in_axes=(0, axis))(state, obs)


def per_seed(fn, config, spec):
    """fn(state, obs, config, spec) for every seed of stacked states: obs [B, d] shared, or [S, B, d]."""
    return partial(_per_seed_apply, fn, config, spec)
