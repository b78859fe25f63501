"""A streamed dataset on the device: a window of equal blocks of its shuffled stream
(tether.data.stream), sampled uniformly inside jit, one block replaced after every chunk.

At period t (the chunk that starts at step t·chunk_size) the window holds blocks t … t+M−1 of the
stream, block b in slot b mod M; after the chunk, block t+M takes the slot of block t. So the
window at any step follows from the step alone, and a resumed run rebuilds it exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tether.algos.core import Batch

FIELDS = ("observations", "next_observations", "actions", "next_actions", "rewards", "terminals",
          "has_next_action")


class Window(NamedTuple):
    """The resident rows, with their next observations and actions written out."""

    observations: jax.Array  # [W, obs_dim]
    next_observations: jax.Array
    actions: jax.Array
    next_actions: jax.Array
    rewards: jax.Array
    terminals: jax.Array  # float32
    has_next_action: jax.Array  # float32: 0 after an episode's last step

    def positions(self, key: jax.Array, batch_size: int) -> jax.Array:
        return jax.random.randint(key, (batch_size,), 0, self.rewards.shape[0])

    def sample(self, key: jax.Array, batch_size: int) -> Batch:
        idx = self.positions(key, batch_size)
        return Batch(
            observations=self.observations[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            next_observations=self.next_observations[idx],
            terminals=self.terminals[idx],
            next_actions=self.next_actions[idx],
            has_next_action=self.has_next_action[idx],
        )


class Feed:
    """Keeps a Window current for a run drawn from `seed` on a StreamedDataset."""

    def __init__(self, stream, seed: int):
        self.stream, self.seed = stream, int(seed)
        self.slots, self.block = stream.slots, stream.block_rows

    def blocks_at(self, period: int) -> list[int]:
        """The stream's block in each slot during `period`."""
        return [period + (s - period) % self.slots for s in range(self.slots)]

    def rows_at(self, period: int) -> np.ndarray:
        """[W]: the dataset row at each of the window's positions during `period`."""
        return np.concatenate([self.stream.block(b, self.seed)["rows"] for b in self.blocks_at(period)])

    def window_at(self, period: int) -> Window:
        """The window of `period`, built a block at a time in place (the whole window is never
        held twice)."""
        window = None
        for b in sorted(self.blocks_at(period)):  # in stream order: each row group decoded once
            slot, block = b % self.slots, self.stream.block(b, self.seed)
            if window is None:
                size = self.slots * self.block
                window = Window(*(jnp.zeros((size, *block[f].shape[1:]), block[f].dtype) for f in FIELDS))
            window = _put(window, tuple(jnp.asarray(block[f]) for f in FIELDS), slot * self.block)
        return window

    def advance(self, window: Window, period: int) -> Window:
        """The window of period + 1, from that of `period`: one block read and written in place."""
        new = self.stream.block(period + self.slots, self.seed)
        start = (period % self.slots) * self.block
        return _put(window, tuple(jnp.asarray(new[f]) for f in FIELDS), start)


def _put_impl(window: Window, block: tuple, start) -> Window:
    return Window(*(jax.lax.dynamic_update_slice_in_dim(w, b, start, 0)
                    for w, b in zip(window, block, strict=True)))


_put = jax.jit(_put_impl, donate_argnums=0)  # the old window's buffers become the new one's
