"""Behavioural cloning for continuous actions: a policy regressed on the logged actions, either
deterministic (mean squared error) or Gaussian (maximum likelihood). It never values an action,
so it is safe by construction and bounded by the behaviour it imitates."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from tether.algos.core import Algorithm, Batch, Metrics, Spec, tanh_actor_graph
from tether.algos.nets import DeterministicActor, GaussianActor, gaussian_log_prob
from tether.errors import ConfigError

POLICIES = ("deterministic", "gaussian")


@dataclass(frozen=True)
class BCConfig:  # behavioural cloning (Pomerleau 1991): regression / maximum likelihood of the logged actions
    policy: str = "deterministic"  # "deterministic": tanh MLP, MSE; "gaussian": tanh mean, learned std, NLL
    learning_rate: float = 1e-3  # Adam step size
    hidden: tuple[int, ...] = (256, 256)
    normalize_observations: bool = False

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise ConfigError(f"bc option policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")


class BCState(NamedTuple):
    params: dict
    opt_state: optax.OptState


def _net(spec: Spec, cfg: BCConfig):
    cls = DeterministicActor if cfg.policy == "deterministic" else GaussianActor
    return cls(cfg.hidden, spec.act_dim)


def _optimizer(cfg: BCConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate)


def init(key: jax.Array, spec: Spec, cfg: BCConfig) -> BCState:
    params = _net(spec, cfg).init(key, jnp.zeros((1, spec.obs_dim)))
    return BCState(params, _optimizer(cfg).init(params))


def _mean(out):
    return out if not isinstance(out, tuple) else out[0]


def update(state: BCState, b: Batch, cfg: BCConfig, spec: Spec) -> tuple[BCState, Metrics]:
    net = _net(spec, cfg)

    def loss_fn(params):
        out = net.apply(params, b.observations)
        mse = ((_mean(out) - b.actions) ** 2).mean()
        if cfg.policy == "deterministic":
            return mse, mse
        return -gaussian_log_prob(*out, b.actions).mean(), mse

    (loss, mse), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = _optimizer(cfg).update(grads, state.opt_state, state.params)
    return BCState(optax.apply_updates(state.params, updates), opt_state), {"loss": loss, "mse": mse}


def act(state: BCState, x: jax.Array, cfg: BCConfig, spec: Spec) -> jax.Array:
    return _mean(_net(spec, cfg).apply(state.params, x))


def action_dist(state: BCState, x: jax.Array, cfg: BCConfig, spec: Spec) -> tuple[jax.Array, jax.Array]:
    """The Gaussian policy N(tanh mean, std²) (clipped when it acts); scale 0 for the
    deterministic one, which has no density."""
    out = _net(spec, cfg).apply(state.params, x)
    if not isinstance(out, tuple):
        return out, jnp.zeros_like(out)
    return out[0], jnp.exp(out[1])


def export_graph(state: BCState, cfg: BCConfig, spec: Spec):
    return tanh_actor_graph(state.params, spec)


ALGORITHM = Algorithm(
    name="bc",
    config=BCConfig,
    action_kind="continuous",
    init=init,
    update=update,
    act=act,
    export_graph=export_graph,
    action_dist=action_dist,
    summary="behavioural cloning, deterministic (MSE) or Gaussian (likelihood) policy",
)
