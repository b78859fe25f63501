"""Continuous-action policies as off-policy evaluation sees them: a Gaussian clipped to the action
bounds (a Gaussian policy, or the stated Gaussian smoothing of a deterministic one) or squashed
into them by tanh (SAC's actor), its log-density at the logged actions, and a fitted Gaussian
model of the behaviour.

Densities are taken in the action space's own units (what a dataset's behavior_probs hold for
continuous actions). A policy clip(μ + σε, low, high) puts probability mass on the bounds; where
the behaviour density comes from the fitted model, which is clipped the same way, a logged action
on a bound is valued by that mass for both policies (`atoms=True`), so a behaviour that saturates
(a controller clipped to its torque limit) is priced consistently.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.scipy.special import log_ndtr as jax_log_ndtr
from scipy.special import log_ndtr, ndtri

from tether.algos.core import SQUASHES, Algorithm, Spec, observation_stats
from tether.algos.nets import MLP, TANH_CLIP
from tether.data.dataset import Dataset
from tether.data.spaces import Box
from tether.progress import Progress

DEFAULT_SMOOTHING = 0.1  # σ in unit actions ([−1, 1] per dimension): 5 % of each dimension's range
BOUND_TOL = 1e-5  # in unit actions: a logged action this close to a bound sits on it
NEAR_ZERO = 1e-3  # a tail probability below this: the action is far outside the behaviour's habits
SAMPLES = 16  # actions per state behind E_π Q(s, ·) for a stochastic policy


def half_range(space: Box) -> np.ndarray:
    return 0.5 * (np.asarray(space.high, np.float64) - np.asarray(space.low, np.float64))


def to_unit(actions: np.ndarray, space: Box) -> np.ndarray:
    low = np.asarray(space.low, np.float64)
    return (np.asarray(actions, np.float64) - low) / half_range(space) - 1.0


def from_unit(unit: np.ndarray, space: Box) -> np.ndarray:
    low = np.asarray(space.low, np.float64)
    return np.clip(low + (np.asarray(unit, np.float64) + 1.0) * half_range(space), low, np.asarray(space.high))


def clipped_gaussian_log_density(mean_u: np.ndarray, std_u: np.ndarray, a_u: np.ndarray, space: Box,
                                 atoms: bool) -> np.ndarray:
    """log density [N] of a_u under clip(N(mean_u, std_u²), −1, 1) per dimension (all in unit
    actions), returned in the action space's units. atoms=True: a dimension on a bound is valued
    by the mass clipped onto it; False: by the Gaussian density (for comparison with logged
    densities, which know nothing of clipping)."""
    std_u = np.broadcast_to(np.asarray(std_u, np.float64), np.shape(mean_u))
    z = (a_u - mean_u) / std_u
    per = -0.5 * z * z - np.log(std_u) - 0.5 * np.log(2.0 * np.pi) - np.log(half_range(space))
    if atoms:
        upper, lower = a_u >= 1.0 - BOUND_TOL, a_u <= -1.0 + BOUND_TOL
        per = np.where(upper, log_ndtr((mean_u - 1.0) / std_u),
                       np.where(lower, log_ndtr((-1.0 - mean_u) / std_u), per))
    return per.sum(axis=-1)


TANH_EDGE = float(np.arctanh(1.0 - BOUND_TOL))  # tanh(u) lies within BOUND_TOL of 1 for u beyond it


def tanh_gaussian_log_density(loc: np.ndarray, scale: np.ndarray, a_u: np.ndarray, space: Box,
                              atoms: bool) -> np.ndarray:
    """log density [N] of a_u under tanh(N(loc, scale²)) per dimension (a_u in unit actions),
    returned in the action space's units: the Gaussian at atanh(a) minus log(1 − a²). atoms=True:
    a dimension on a bound (within BOUND_TOL) is valued by the mass tanh puts within BOUND_TOL of
    it, as the clipped Gaussian's is by the mass clipped onto it; False: by the density just
    inside (TANH_CLIP)."""
    scale = np.broadcast_to(np.asarray(scale, np.float64), np.shape(loc))
    a = np.clip(a_u, -TANH_CLIP, TANH_CLIP)
    z = (np.arctanh(a) - loc) / scale
    per = (-0.5 * z * z - np.log(scale) - 0.5 * np.log(2.0 * np.pi) - np.log1p(-a * a)
           - np.log(half_range(space)))
    if atoms:
        upper, lower = a_u >= 1.0 - BOUND_TOL, a_u <= -1.0 + BOUND_TOL
        per = np.where(upper, log_ndtr((loc - TANH_EDGE) / scale),
                       np.where(lower, log_ndtr((-TANH_EDGE - loc) / scale), per))
    return per.sum(axis=-1)


def log_density(loc: np.ndarray, scale: np.ndarray, a_u: np.ndarray, space: Box, atoms: bool,
                squash: str) -> np.ndarray:
    """log density [N] of unit actions a_u under the Gaussian N(loc, scale²) mapped into [−1, 1]
    by `squash` (algos.core.SQUASHES), in the action space's units."""
    if squash == "tanh":
        return tanh_gaussian_log_density(loc, scale, a_u, space, atoms)
    return clipped_gaussian_log_density(loc, scale, a_u, space, atoms)


def tail_probability(mean_u: np.ndarray, std_u: np.ndarray, a_u: np.ndarray) -> np.ndarray:
    """[N] the smallest over dimensions of P(|X − μ| ≥ |a − μ|) under N(μ, σ²) per dimension, or
    the clipped mass where a sits on a bound: how ordinary the action is for that Gaussian."""
    std_u = np.broadcast_to(np.asarray(std_u, np.float64), np.shape(mean_u))
    tail = np.exp(np.log(2.0) + log_ndtr(-np.abs(a_u - mean_u) / std_u))
    tail = np.where(a_u >= 1.0 - BOUND_TOL, np.exp(log_ndtr((mean_u - 1.0) / std_u)), tail)
    tail = np.where(a_u <= -1.0 + BOUND_TOL, np.exp(log_ndtr((-1.0 - mean_u) / std_u)), tail)
    return tail.min(axis=-1)


NEAR_ZERO_Z = float(ndtri(1.0 - NEAR_ZERO / 2))  # 3.29: |z| beyond it has tail probability < NEAR_ZERO


# ---------------------------------------------------------------------- policies


@dataclass
class GaussianPolicy:
    """a ~ clip(N(mean(s), diag std(s)²), low, high), in the action space's units; or with
    squash="tanh", a = from_unit(tanh(u)), u ~ N(mean(s), diag std(s)²), mean and std then being
    u's (unitless, before the squash: SAC's actor).

    mean_fn(obs [N, d_obs]) -> [N, d]; std: a number, one per dimension, or a function of obs.
    Every estimator evaluates this policy: FQE backs up sampled actions, IS weighs by its density.
    """

    mean_fn: object
    std: object
    action_space: Box
    name: str = "gaussian"
    squash: str = "clip"

    smoothing = None  # the policy is itself stochastic: nothing is added for the IS family

    def __post_init__(self):
        if self.squash not in SQUASHES:
            raise ValueError(f"squash must be one of {', '.join(SQUASHES)}, got {self.squash!r}")

    def gaussian(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(observations, np.float32)
        mean = np.asarray(self.mean_fn(obs), np.float64).reshape(len(obs), self.action_space.dim)
        std = self.std(obs) if callable(self.std) else self.std
        return mean, np.broadcast_to(np.asarray(std, np.float64), mean.shape).copy()

    def unit_gaussian(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(loc, scale) of the Gaussian in unit actions, before the squash."""
        mean, std = self.gaussian(observations)
        if self.squash == "tanh":
            return mean, std
        return to_unit(mean, self.action_space), std / half_range(self.action_space)

    def describe(self) -> str:
        return f"{self.name}: {squash_words(self.squash)}"


def squash_words(squash: str) -> str:
    return {"clip": "a Gaussian policy clipped to the action bounds",
            "tanh": "a Gaussian policy squashed into the action bounds by tanh"}[squash]


@dataclass
class DeterministicPolicy:
    """a = fn(s) (e.g. a scripted controller). FQE evaluates fn itself; the density-based
    estimators (IS family, DR, WDR) evaluate its Gaussian smoothing clip(fn(s) + σ·half_range·ε),
    σ = `smoothing` in unit actions (0 refuses them: a deterministic policy has no density)."""

    fn: object
    action_space: Box
    smoothing: float = DEFAULT_SMOOTHING
    name: str = "policy"

    def actions(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations, np.float32)
        return np.asarray(self.fn(obs), np.float64).reshape(len(obs), self.action_space.dim)

    def gaussian(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean = self.actions(observations)
        return mean, np.broadcast_to(self.smoothing * half_range(self.action_space), mean.shape).copy()

    def describe(self) -> str:
        return smoothing_words(self.name, self.smoothing, self.action_space)


def smoothing_words(name: str, sigma: float, space: Box) -> str:
    scale = ", ".join(f"{s:.3g}" for s in sigma * half_range(space))
    return (f"{name}: FQE evaluates the deterministic policy; IS, PDIS, WIS, CWPDIS, DR and WDR its "
            f"Gaussian smoothing clip(π(s) + N(0, σ²)), σ = {sigma:g} in unit actions ({scale} in "
            "action units)" if sigma > 0 else
            f"{name}: deterministic, smoothing 0: only FQE applies (no density for importance weights)")


def squash_of(policy) -> str:
    """How the policy's Gaussian maps into the bounds: "clip" unless it says "tanh"."""
    return getattr(policy, "squash", "clip")


def density_stats(policy, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(loc, scale) in unit actions of the Gaussian the density-based estimators evaluate, before
    the policy's squash (squash_of)."""
    if hasattr(policy, "unit_gaussian"):
        return policy.unit_gaussian(observations)
    mean, std = policy.gaussian(observations)
    space = policy.action_space
    return to_unit(mean, space), std / half_range(space)


def fqe_action_stats(policy, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(loc, scale) in unit actions of the actions FQE backs up: scale 0 for a deterministic
    policy (its own action, not the smoothing), the policy's own Gaussian otherwise."""
    loc, scale = density_stats(policy, observations)
    if policy.smoothing is not None:
        return np.clip(loc, -1.0, 1.0), np.zeros_like(loc)
    return loc, scale


def sample_unit(mean_u: np.ndarray, std_u: np.ndarray, k: int, rng: np.random.Generator,
                squash: str = "clip") -> np.ndarray:
    """[N, k, d] samples in unit actions of N(mean, std²) clipped or tanh-squashed into [−1, 1]
    (k = 1 and no noise where std is 0: a deterministic action, already in the bounds)."""
    if not np.any(std_u > 0):
        return (np.tanh(mean_u) if squash == "tanh" else np.clip(mean_u, -1.0, 1.0))[:, None, :]
    eps = rng.standard_normal((mean_u.shape[0], k, mean_u.shape[1]))
    u = mean_u[:, None] + std_u[:, None] * eps
    return np.tanh(u) if squash == "tanh" else np.clip(u, -1.0, 1.0)


def on_bounds(dataset: Dataset) -> float:
    """The share of logged steps whose action sits on a bound in some dimension."""
    a_u = to_unit(dataset.actions, dataset.action_space)
    return float(np.mean(np.any(np.abs(a_u) >= 1.0 - BOUND_TOL, axis=1)))


# ---------------------------------------------------------------------- the behaviour's Gaussian


@dataclass(frozen=True)
class GaussianBCConfig:  # behavioural cloning by maximum likelihood of a clipped Gaussian (a Tobit model)
    learning_rate: float = 1e-3
    hidden: tuple[int, ...] = (64, 64)


class GBCState(NamedTuple):
    params: dict  # {"mean": MLP, "log_std": [d]}
    opt_state: optax.OptState


def _gbc_net(spec: Spec, cfg: GaussianBCConfig) -> MLP:
    return MLP(cfg.hidden, spec.act_dim)  # linear output: the mean may lie beyond a bound


def _gbc_init(key, spec: Spec, cfg: GaussianBCConfig) -> GBCState:
    params = {"mean": _gbc_net(spec, cfg).init(key, jnp.zeros((1, spec.obs_dim))),
              "log_std": jnp.zeros((spec.act_dim,), jnp.float32)}
    return GBCState(params, optax.adam(cfg.learning_rate).init(params))


def _gbc_update(state: GBCState, batch, cfg: GaussianBCConfig, spec: Spec):
    net = _gbc_net(spec, cfg)
    obs = batch.observations  # normalised and
    a = batch.actions  # unit actions: behavior_model hands the engine its data so

    def loss_fn(params):
        mu = net.apply(params["mean"], obs)
        log_std = jnp.clip(params["log_std"], -7.0, 2.0)
        std = jnp.exp(log_std)
        inner = 0.5 * ((a - mu) / std) ** 2 + log_std
        nll = jnp.where(a >= 1.0 - BOUND_TOL, -jax_log_ndtr((mu - 1.0) / std),
                        jnp.where(a <= -1.0 + BOUND_TOL, -jax_log_ndtr((-1.0 - mu) / std), inner))
        return nll.sum(-1).mean()

    loss, grads = jax.value_and_grad(loss_fn)(state.params)
    updates, opt_state = optax.adam(cfg.learning_rate).update(grads, state.opt_state, state.params)
    return GBCState(optax.apply_updates(state.params, updates), opt_state), {"loss": loss}


def _gbc_act(state: GBCState, obs, cfg: GaussianBCConfig, spec: Spec):
    return jnp.clip(_gbc_net(spec, cfg).apply(state.params["mean"], obs), -1.0, 1.0)  # obs normalised


GAUSSIAN_BC = Algorithm(name="gaussian-bc", config=GaussianBCConfig, action_kind="continuous",
                        init=_gbc_init, update=_gbc_update, act=_gbc_act,
                        summary="the behaviour's clipped-Gaussian model (off-policy evaluation)")


@functools.lru_cache(maxsize=16)
def runner(algorithm: Algorithm, cfg, spec: Spec, batch_size: int, data_axis=None):
    """The engine's chunk runner, kept per (algorithm, config, spec): a new one would compile again
    on every call of `tether ope` in one process, for the same shapes. Its data are prepared
    already: observations normalised and actions in unit terms, once, on the host."""
    from tether.engine import chunk_runner

    return chunk_runner(algorithm, cfg, spec, batch_size, data_axis=data_axis, prepared=True)


def normalizer(dataset: Dataset):
    """obs ↦ (obs − mean) / std with the dataset's statistics (algos.core.observation_stats)."""
    mean, std = (np.asarray(x, np.float32) for x in observation_stats(dataset.observations))
    return lambda obs: ((np.asarray(obs, np.float32) - mean) / std).astype(np.float32)


def behavior_model(dataset: Dataset, steps: int = 3000, seed: int = 0, hidden=(64, 64)):
    """(mean [N, d], std [d]) in unit actions of the behaviour at the logged states: a Gaussian
    behavioural-cloning model (MLP mean, state-independent std, as the continuous bc algorithm's
    Gaussian option) fitted on the engine by maximum likelihood of the logged actions as a
    *clipped* Gaussian, so actions saturated on a bound count as the mass beyond it rather than
    as ordinary points (which would shrink the fitted std)."""
    from tether.engine import DeviceData

    space = dataset.action_space
    spec = Spec(dataset.obs_dim, space)  # observations are normalised here, so runners are shared
    normalize = normalizer(dataset)
    a_u = to_unit(dataset.actions, space)
    cfg = GaussianBCConfig(hidden=tuple(hidden))
    base = DeviceData.from_dataset(dataset)
    data = base._replace(observations=jnp.asarray(normalize(np.asarray(base.observations))),
                         actions=jnp.asarray(a_u, jnp.float32))
    key = jax.random.PRNGKey(seed + 31_337)
    states = jax.jit(jax.vmap(lambda k: _gbc_init(k, spec, cfg)))(key[None])
    # log σ starts at the logged actions' overall log std: from 0, Adam would spend thousands of
    # steps of about one learning rate each walking it down
    start = jnp.asarray(np.log(np.maximum(a_u.std(axis=0), 1e-3)), jnp.float32)[None]
    states = states._replace(params={**states.params, "log_std": start})
    carry = (states, jax.random.fold_in(key, 1)[None])
    run = runner(GAUSSIAN_BC, cfg, spec, 256)
    done = 0
    with Progress("behaviour model (Gaussian BC)", steps) as advance:
        while done < steps:
            n = min(1000, steps - done)
            carry, _ = run(carry, data, n)
            done += n
            advance(n)
    params = jax.tree.map(lambda x: x[0], carry[0].params)
    apply = jax.jit(lambda o: _gbc_net(spec, cfg).apply(params["mean"], o))
    mean_u = np.concatenate([np.asarray(apply(jnp.asarray(normalize(dataset.observations[i:i + 65_536]))))
                             for i in range(0, dataset.num_steps, 65_536)]).astype(np.float64)
    return mean_u, np.exp(np.clip(np.asarray(params["log_std"], np.float64), -7.0, 2.0))
