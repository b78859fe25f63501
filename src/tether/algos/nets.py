"""Networks shared by the algorithms: MLPs and the heads on top of them."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np


class MLP(nn.Module):
    """ReLU hidden layers, then a linear output layer of size `out`."""

    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class Ensemble(nn.Module):
    """`size` independent MLPs evaluated as one stacked network: outputs [size, batch, out].

    Twin critics and Q ensembles run as batched matmuls instead of `size` separate ones.
    """

    hidden: Sequence[int]
    out: int
    size: int

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        stacked = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            axis_size=self.size,
        )
        return stacked(hidden=self.hidden, out=self.out)(x)


def mlp_layers(params, member: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (kernel, bias) pairs of an MLP's parameters in order, or of one member of an
    Ensemble's: the form a PolicyGraph holds."""
    tree = params["params"]
    if member is not None:
        (tree,) = tree.values()  # the single vmapped MLP
    layers = []
    for i in range(len(tree)):
        kernel, bias = np.asarray(tree[f"Dense_{i}"]["kernel"]), np.asarray(tree[f"Dense_{i}"]["bias"])
        layers.append((kernel, bias) if member is None else (kernel[member], bias[member]))
    return layers
