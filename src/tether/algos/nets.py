"""Networks shared by the algorithms: MLPs and the heads on top of them."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def orthogonal(gain: float):
    """Flax's orthogonal initializer in distribution (a Haar-random orthonormal matrix times gain,
    as QR of a Gaussian with R's diagonal made positive), by Gram–Schmidt in plain matmuls. XLA's
    CPU QR, batched over the seeds' vmap inside jit, deadlocked on this 2-core machine for some
    layer shapes (11 → 256, Hopper's IQL); these ops cannot."""

    def init(key, shape, dtype=jnp.float32):
        rows, cols = int(np.prod(shape[:-1])), shape[-1]
        n, m = max(rows, cols), min(rows, cols)
        earlier = jnp.arange(m)

        def column(j, q):  # columns < j are orthonormal; column j loses its projection on them
            v = q[:, j]
            for _ in range(2):  # twice: float32 orthogonality to ~1e-7 ("twice is enough")
                v = v - q @ jnp.where(earlier < j, q.T @ v, 0.0)
            return q.at[:, j].set(v / jnp.linalg.norm(v))

        q = jax.lax.fori_loop(0, m, column, jax.random.normal(key, (n, m), jnp.float32))
        return (gain * (q if rows >= cols else q.T)).reshape(shape).astype(dtype)

    return init


def uniform(bound: float):
    """U(−bound, bound)."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


# How a Dense layer's kernel and bias are first drawn, by name; each takes the layer's fan-in.
INITS = {
    # Flax's default: LeCun-normal kernels, zero biases
    "lecun": lambda fan_in: {},
    # the IQL authors' code: orthogonal kernels of gain √2 in every layer, zero biases
    "orthogonal": lambda fan_in: {"kernel_init": orthogonal(float(np.sqrt(2.0)))},
    # torch.nn.Linear's default (so d3rlpy's): kernel and bias U(±1/√fan_in)
    "torch": lambda fan_in: {"kernel_init": uniform(fan_in**-0.5), "bias_init": uniform(fan_in**-0.5)},
}


class MLP(nn.Module):
    """ReLU hidden layers, then a linear output layer of size `out`."""

    hidden: Sequence[int]
    out: int
    layer_norm: bool = False  # LayerNorm after each hidden ReLU (ReBRAC's critic, as its authors' code)
    weight_init: str = "lecun"  # a key of INITS

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        def dense(width: int, x: jnp.ndarray) -> jnp.ndarray:
            return nn.Dense(width, **INITS[self.weight_init](x.shape[-1]))(x)

        for width in self.hidden:
            x = nn.relu(dense(width, x))
            if self.layer_norm:
                x = nn.LayerNorm()(x)
        return dense(self.out, x)


class Ensemble(nn.Module):
    """`size` independent MLPs evaluated as one stacked network: outputs [size, batch, out].

    Twin critics and Q ensembles run as batched matmuls instead of `size` separate ones.
    """

    hidden: Sequence[int]
    out: int
    size: int
    split_inputs: bool = False  # x is [size, ...]: member i sees x[i] (same parameters either way)
    layer_norm: bool = False
    weight_init: str = "lecun"  # as MLP's

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        stacked = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=0 if self.split_inputs else None,
            axis_size=self.size,
        )
        return stacked(hidden=self.hidden, out=self.out, layer_norm=self.layer_norm, weight_init=self.weight_init)(x)


def mlp_layers(params, member: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (kernel, bias) pairs of an MLP's parameters in order, or of one member of an
    Ensemble's: the form a PolicyGraph holds."""
    tree = params["params"]
    if member is not None:
        (tree,) = tree.values()  # the single vmapped MLP
    # a PolicyGraph's nets are Dense + ReLU only; a LayerNorm MLP (ReBRAC's critic) has no export
    assert not any(name.startswith("LayerNorm") for name in tree), "a LayerNorm MLP cannot be exported"
    layers = []
    for i in range(len(tree)):
        kernel, bias = np.asarray(tree[f"Dense_{i}"]["kernel"]), np.asarray(tree[f"Dense_{i}"]["bias"])
        layers.append((kernel, bias) if member is None else (kernel[member], bias[member]))
    return layers


# ---------------------------------------------------------------- continuous actions
# Policies act in [−1, 1]^d (tether.algos.core.to_unit maps the data's bounds there).

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
TANH_CLIP = 1.0 - 1e-6  # where a logged action sits on a bound, its atanh is taken just inside


class DeterministicActor(nn.Module):
    """a = tanh(MLP(s)): TD3's actor (Fujimoto et al. 2018)."""

    hidden: Sequence[int]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        return jnp.tanh(MLP(self.hidden, self.act_dim)(obs))


class TanhGaussianActor(nn.Module):
    """A Gaussian of state-dependent mean and log std, squashed by tanh: SAC's actor
    (Haarnoja et al. 2018, Appendix C). Returns (mean, log_std) before the squash."""

    hidden: Sequence[int]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        out = MLP(self.hidden, 2 * self.act_dim)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class GaussianActor(nn.Module):
    """A Gaussian with a tanh mean and a state-independent log std, not squashed: the actor of
    IQL and AWAC's reference code. Returns (mean, log_std broadcast to the mean's shape)."""

    hidden: Sequence[int]
    act_dim: int
    log_std_init: float = 0.0  # the IQL and AWAC authors' code: std 1 at the start
    weight_init: str = "lecun"  # as MLP's

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        mean = jnp.tanh(MLP(self.hidden, self.act_dim, weight_init=self.weight_init)(obs))
        log_std = self.param("log_std", nn.initializers.constant(self.log_std_init), (self.act_dim,))
        return mean, jnp.broadcast_to(jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX), mean.shape)


def gaussian_log_prob(mean: jnp.ndarray, log_std: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """log N(x; mean, exp(log_std)²), summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def tanh_log_prob(mean: jnp.ndarray, log_std: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
    """log π(a) of a = tanh(u), u ~ N(mean, std): the Gaussian at atanh(a) minus the tanh's
    log-Jacobian Σ log(1 − a²) (Haarnoja et al. 2018, Eq. 21)."""
    a = jnp.clip(action, -TANH_CLIP, TANH_CLIP)
    return gaussian_log_prob(mean, log_std, jnp.arctanh(a)) - jnp.sum(jnp.log1p(-(a**2)), axis=-1)


def sample_tanh_gaussian(key, mean: jnp.ndarray, log_std: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(a, log π(a)): a reparameterised sample a = tanh(mean + std·ε) and its log-probability,
    with the Jacobian in the numerically stable form 2(log 2 − u − softplus(−2u))."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    log_jac = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), gaussian_log_prob(mean, log_std, u) - jnp.sum(log_jac, axis=-1)


class Critic(nn.Module):
    """Q(s, a) for `size` critics as ONE stacked network on concat(s, a): [size, batch].

    Twin critics (size 2) and SAC-N/EDAC ensembles run as batched matmuls (nets.Ensemble).
    Extra leading axes of obs and actions (several sampled actions per state) are kept."""

    hidden: Sequence[int]
    size: int = 2
    split_inputs: bool = False  # obs and actions are [size, ...], one slice per member (EDAC)
    layer_norm: bool = False  # LayerNorm after each hidden ReLU (ReBRAC)
    weight_init: str = "lecun"  # as MLP's

    @nn.compact
    def __call__(self, obs: jnp.ndarray, actions: jnp.ndarray) -> jnp.ndarray:
        x = jnp.concatenate([obs, actions], axis=-1)
        return Ensemble(self.hidden, 1, self.size, self.split_inputs, self.layer_norm,
                        self.weight_init, name="Ensemble_0")(x)[..., 0]
