"""The Algorithm protocol: what the training engine needs from every algorithm, and nothing more."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tether.data.spaces import ActionSpace, Box, Discrete

Metrics = dict[str, jax.Array]


class Batch(NamedTuple):
    """A minibatch of transitions, sampled on the device by the engine."""

    observations: jax.Array  # [B, obs_dim]
    actions: jax.Array  # [B] int32 or [B, act_dim] float32
    rewards: jax.Array  # [B]
    next_observations: jax.Array  # [B, obs_dim]
    terminals: jax.Array  # [B] float32: 1.0 where the episode really ended (no bootstrap)


@dataclass(frozen=True)
class Spec:
    """What an algorithm may know about the data before it sees a batch."""

    obs_dim: int
    action_space: ActionSpace

    @property
    def num_actions(self) -> int:
        assert isinstance(self.action_space, Discrete)
        return self.action_space.n

    @property
    def act_dim(self) -> int:
        assert isinstance(self.action_space, Box)
        return self.action_space.dim

    def to_dict(self) -> dict:
        return {"obs_dim": self.obs_dim, "action_space": self.action_space.to_dict()}


POLICY_RULES = ("argmax", "constrained_argmax")


@dataclass(frozen=True)
class PolicyGraph:
    """A greedy policy as plain arrays and one of a few fixed rules: what `tether export` writes.

    x = (obs − obs_mean) / obs_std when a normaliser is given (obs_std already holds any ε), else
    obs. Each net is an MLP on x: (kernel [in, out], bias [out]) pairs with ReLU between them, and
    its output is one of the exported outputs, under its name. Rules:
      argmax:             action = argmax_a nets[score](x)
      constrained_argmax: action = argmax of nets[score](x) over the actions a with
                          softmax(nets[behavior](x))_a / max_a' softmax(...)_a' > threshold
    Names the export checks against the JAX policy: "q_values" equals the algorithm's q_values,
    and softmax("logits") its action_probs.
    """

    nets: dict[str, list[tuple[np.ndarray, np.ndarray]]]
    rule: str
    score: str
    behavior: str | None = None
    threshold: float | None = None
    obs_mean: np.ndarray | None = None
    obs_std: np.ndarray | None = None

    def __post_init__(self):
        assert self.rule in POLICY_RULES, self.rule
        assert self.score in self.nets and (self.rule == "argmax" or self.behavior in self.nets)

    def with_normalizer(self, mean, std) -> PolicyGraph:
        return dataclasses.replace(self, obs_mean=np.asarray(mean, np.float32),
                                   obs_std=np.asarray(std, np.float32))


@dataclass(frozen=True)
class Algorithm:
    """One algorithm file's public face.

    init(key, spec, cfg) -> state: a pytree of every parameter, optimiser state and counter.
    update(state, batch, cfg, spec) -> (state, metrics): one gradient step, pure, jit-able.
    act(state, obs, cfg, spec) -> actions: the evaluation policy on a batch of observations.
    action_probs(state, obs, cfg, spec) -> [B, n] (discrete only): the policy's distribution,
    for exact evaluation on tabular problems and for off-policy evaluation.
    q_values(state, obs, cfg, spec) -> [B, n] (discrete value-based only): the learned Q.
    policy(state, cfg, spec) -> PolicyGraph: one seed's `act` as plain arrays, for export.
    """

    name: str
    config: type
    action_kind: str  # "discrete" or "continuous"
    init: Callable[[jax.Array, Spec, Any], Any]
    update: Callable[[Any, Batch, Any, Spec], tuple[Any, Metrics]]
    act: Callable[[Any, jax.Array, Any, Spec], jax.Array]
    action_probs: Callable[[Any, jax.Array, Any, Spec], jax.Array] | None = None
    q_values: Callable[[Any, jax.Array, Any, Spec], jax.Array] | None = None
    summary: str = ""
    policy: Callable[[Any, Any, Spec], PolicyGraph] | None = None

    def make_config(self, overrides: dict | None = None):
        """The config with overrides applied; unknown keys are refused by name."""
        from tether.errors import ConfigError

        overrides = dict(overrides or {})
        names = {f.name: f for f in dataclasses.fields(self.config)}
        unknown = sorted(set(overrides) - set(names))
        if unknown:
            raise ConfigError(
                f"{self.name} has no option {', '.join(unknown)}; its options are {', '.join(names)}"
            )
        typed = {}
        for key, value in overrides.items():
            default = getattr(self.config(), key)
            try:
                if isinstance(default, tuple):
                    items = value if isinstance(value, (list, tuple)) else [value]
                    cast = type(default[0]) if default else (lambda x: x)
                    typed[key] = tuple(cast(x) for x in items)
                elif isinstance(default, bool) and isinstance(value, str):
                    typed[key] = {"true": True, "false": False}[value.lower()]
                else:
                    typed[key] = type(default)(value)
            except (TypeError, ValueError, KeyError):
                raise ConfigError(
                    f"{self.name} option {key} must be {type(default).__name__}, got {value!r}"
                ) from None
        return self.config(**typed)


def masked_max(q: jax.Array, mask: jax.Array) -> jax.Array:
    """max over the last axis of q where mask is True (mask must have at least one True)."""
    return jnp.max(jnp.where(mask, q, -jnp.inf), axis=-1)


def ood_q(q: jax.Array, actions: jax.Array) -> jax.Array:
    """Per row, the largest Q over the actions the row's logged action is not (discrete)."""
    others = jnp.arange(q.shape[-1])[None, :] != actions[:, None]
    return masked_max(q, others)


def polyak(target, online, tau: float):
    """target ← (1 − τ) target + τ online, leaf by leaf."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def take(q: jax.Array, actions: jax.Array) -> jax.Array:
    """q[i, actions[i]] for each row i."""
    return jnp.take_along_axis(q, actions[:, None], axis=-1)[:, 0]
