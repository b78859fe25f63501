"""Fitted Q evaluation for continuous actions, on the engine's scan-chunk runner.

FQE (Le, Voloshin & Yue 2019, Alg. 3) with a critic Q(s, a) on the concatenated observation and
unit action (tether.algos.nets.Critic): y = r + γ (1 − terminal) Q_target(s', a'), a' the
evaluated policy's action at s' — its deterministic action, or a fresh sample of its Gaussian,
clipped or tanh-squashed as the policy is.
The policy is queried once on the host for every observation (its action mean and std there), so
the update stays a pure jitted function; several policies and bootstrap refits train at once as
vmapped members that share the dataset and differ only in those statistics and their resample.
V̂(s) = E_{a~π} Q(s, a) (one action, or SAMPLES of them), and the value is V̂ averaged over the
dataset's initial states.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tether.algos.core import Algorithm, Metrics, Spec
from tether.algos.nets import Critic
from tether.data.dataset import Dataset
from tether.engine import DeviceData
from tether.ope import continuous as c
from tether.ope.core import OPEError, Policy, check_policy, dataset_gamma
from tether.ope.fqe import FQEConfig, divergence_of, episode_resamples, train_members


class CFQEState(NamedTuple):
    params: dict
    target_params: dict
    opt_state: optax.OptState
    step: jax.Array


class CFQEBatch(NamedTuple):
    observations: jax.Array
    actions: jax.Array  # [B, d] unit actions
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array
    next_actions: jax.Array  # [B, d] unit actions of the evaluated policy at s'


class CFQEData(NamedTuple):
    """The dataset once on the device (unit actions), the policies' action statistics at every
    observation [P, N + E, d], and per member its policy's index and resample's cumulative counts."""

    base: DeviceData
    next_mean: jax.Array  # [P, N + E, d]
    next_std: jax.Array  # [P, N + E, d], 0 for a deterministic policy
    tanh: jax.Array  # [P] bool: the policy squashes its Gaussian by tanh (else clips it)
    policy: jax.Array  # [M] int32 (vmapped: a scalar per member)
    cum_counts: jax.Array  # [M, N] int32

    def sample(self, key: jax.Array, batch_size: int) -> CFQEBatch:
        k_idx, k_eps = jax.random.split(key)
        u = jax.random.randint(k_idx, (batch_size,), 0, self.cum_counts[-1])
        idx = jnp.searchsorted(self.cum_counts, u, side="right")
        b = self.base
        nxt = b.next_index[idx]
        mean, std = self.next_mean[self.policy, nxt], self.next_std[self.policy, nxt]
        u = mean + std * jax.random.normal(k_eps, mean.shape)
        a_next = jnp.where(self.tanh[self.policy], jnp.tanh(u), jnp.clip(u, -1.0, 1.0))
        return CFQEBatch(b.observations[idx], b.actions[idx], b.rewards[idx], b.observations[nxt],
                         b.terminals[idx], a_next)


MEMBER_AXES = CFQEData(base=None, next_mean=None, next_std=None, tanh=None, policy=0, cum_counts=0)


def critic(cfg: FQEConfig) -> Critic:
    return Critic(cfg.hidden, size=1)


def init(key: jax.Array, spec: Spec, cfg: FQEConfig) -> CFQEState:
    params = critic(cfg).init(key, jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim)))
    return CFQEState(params, params, optax.adam(cfg.learning_rate).init(params), jnp.zeros((), jnp.int32))


def q_at(params, obs: jax.Array, unit_actions: jax.Array, cfg: FQEConfig, spec: Spec) -> jax.Array:
    """Q̂ at (normalised) observations and unit actions."""
    return critic(cfg).apply(params, obs, unit_actions)[0]


def update(state: CFQEState, batch: CFQEBatch, cfg: FQEConfig, spec: Spec) -> tuple[CFQEState, Metrics]:
    q_next = q_at(state.target_params, batch.next_observations, batch.next_actions, cfg, spec)
    target = batch.rewards + cfg.gamma * (1.0 - batch.terminals) * q_next  # π's action, never a max

    def loss_fn(params):
        q = q_at(params, batch.observations, batch.actions, cfg, spec)
        td = q - target
        return jnp.mean(td ** 2), (q, td)

    (loss, (q, td)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = optax.adam(cfg.learning_rate).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    step = state.step + 1
    copy = step % cfg.target_update_period == 0
    target_params = jax.tree.map(lambda p, t: jnp.where(copy, p, t), params, state.target_params)
    # q_ood: Q at the policy's own (next-state) actions, the ones the data may not show
    metrics = {"loss": loss, "q_data": q.mean(), "q_ood": q_next.mean(), "td_error": jnp.abs(td).mean()}
    return CFQEState(params, target_params, opt_state, step), metrics


def act(state: CFQEState, obs: jax.Array, cfg: FQEConfig, spec: Spec) -> jax.Array:
    return jnp.zeros(obs.shape[:-1] + (spec.act_dim,))  # FQE values a given policy; it has none


ALGORITHM = Algorithm(name="fqe", config=FQEConfig, action_kind="continuous", init=init, update=update,
                      act=act, summary="fitted Q evaluation of a given continuous policy")


# ---------------------------------------------------------------------- fitting


@dataclass
class ContinuousFQEFit:
    """FQE fitted for each policy, as the numbers the estimators need, per member.

    Member 0 is the fit on the whole dataset; members 1..K the fits on bootstrap resamples.
    q_logged: Q̂(s_i, a_i) at the logged actions; v: V̂(s_i) = E_π Q̂(s_i, ·) for the actions FQE
    backs up; v_density: member 0's E Q̂(s_i, ·) under the Gaussian the density-based estimators
    evaluate (the smoothing of a deterministic policy; equal to v for a Gaussian policy).
    """

    q_logged: list[np.ndarray]  # per policy: [1 + K, N]
    v: list[np.ndarray]  # per policy: [1 + K, N]
    v_density: list[np.ndarray]  # per policy: [N]
    starts: np.ndarray  # [E]
    counts: np.ndarray  # [K, E]
    metrics: list[list[dict]]
    steps: int
    config: FQEConfig

    def values(self, p: int) -> np.ndarray:
        """[1 + K] V̂(s0) averaged over each member's initial states (its resample's episodes)."""
        v0 = self.v[p][:, self.starts]
        e = v0.shape[1]
        boot = np.einsum("ke,ke->k", self.counts, v0[1:]) / e if len(self.counts) else np.zeros(0)
        return np.concatenate([[v0[0].mean()], boot])

    def dr_model(self, p: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q̂ at the logged actions, V̂ under the density-based estimators' policy): DR's model."""
        return self.q_logged[p][0], self.v_density[p]

    def divergence(self, p: int, dataset: Dataset) -> str | None:
        return divergence_of(float(self.values(p)[0]), self.v[p][0], dataset, self.config.gamma)


def fit(policies: list[Policy], dataset: Dataset, *, gamma: float | None = None, steps: int = 20_000,
        bootstrap: int = 0, seed: int = 0, batch_size: int = 256, chunk_size: int = 1000,
        config: dict | None = None) -> ContinuousFQEFit:
    """Train continuous FQE for every policy (and `bootstrap` resamples of episodes each), at once."""
    if not policies:
        raise OPEError("no policies to evaluate")
    if dataset.discrete:
        raise OPEError(f"{dataset.origin} has discrete actions: use tether.ope.fqe")
    for p in policies:
        check_policy(p, dataset)
    g = dataset_gamma(dataset, gamma)
    cfg = ALGORITHM.make_config({**(config or {}), "gamma": g})
    space = dataset.action_space
    spec = Spec(dataset.obs_dim, space)  # observations are normalised here, so runners are shared
    normalize = c.normalizer(dataset)
    all_obs = np.concatenate([dataset.observations, dataset.final_observations])
    stats = [c.fqe_action_stats(p, all_obs) for p in policies]
    for p, (m, s) in zip(policies, stats, strict=True):
        if not (np.isfinite(m).all() and np.isfinite(s).all() and (s >= 0).all()):
            raise OPEError(f"the policy {getattr(p, 'name', '')} gave non-finite actions or a negative "
                           f"std on {dataset.origin}")

    counts, cum = episode_resamples(dataset, bootstrap, seed)
    k1 = 1 + bootstrap
    members = len(policies) * k1
    base = DeviceData.from_dataset(dataset)._replace(
        observations=jnp.asarray(normalize(all_obs)),
        actions=jnp.asarray(c.to_unit(dataset.actions, space), jnp.float32))
    data = CFQEData(base, jnp.asarray(np.stack([m for m, _ in stats]), jnp.float32),
                    jnp.asarray(np.stack([s for _, s in stats]), jnp.float32),
                    jnp.asarray([c.squash_of(p) == "tanh" for p in policies]),
                    jnp.asarray(np.repeat(np.arange(len(policies)), k1), jnp.int32),
                    jnp.asarray(np.tile(cum, (len(policies), 1))))

    run = c.runner(ALGORITHM, cfg, spec, batch_size, data_axis=MEMBER_AXES)
    states, host = train_members(init, cfg, spec, run, data, members, seed, steps, chunk_size)
    params = states.params

    obs = normalize(dataset.observations)
    q_logged = _q(params, cfg, spec, obs, np.asarray(base.actions)[:, None, :])[..., 0]  # [M, N]
    rng = np.random.default_rng(seed + 104_723)
    v, v_density = [], []
    for i, p in enumerate(policies):
        m, s = stats[i][0][: dataset.num_steps], stats[i][1][: dataset.num_steps]  # policy's own units
        sl = slice(i * k1, (i + 1) * k1)
        member = jax.tree.map(lambda x, sl=sl: x[sl], params)
        v.append(_q(member, cfg, spec, obs, c.sample_unit(m, s, c.SAMPLES, rng, c.squash_of(p))).mean(axis=2))
        if p.smoothing is not None and p.smoothing > 0:
            dm, ds = c.density_stats(p, dataset.observations)
            first = jax.tree.map(lambda x, i=i: x[i * k1:i * k1 + 1], params)
            v_density.append(_q(first, cfg, spec, obs, c.sample_unit(dm, ds, c.SAMPLES, rng)).mean(axis=2)[0])
        else:
            v_density.append(v[-1][0])
    if not (np.isfinite(q_logged).all() and all(np.isfinite(x).all() for x in v)):
        raise OPEError(f"FQE diverged on {dataset.origin} (non-finite Q values); lower learning_rate "
                       "or raise target_update_period")
    return ContinuousFQEFit(
        q_logged=[q_logged[i * k1:(i + 1) * k1] for i in range(len(policies))], v=v, v_density=v_density,
        starts=dataset.episode_starts, counts=counts,
        metrics=[[{k: float(x[i * k1 + j]) for k, x in host.items()} for j in range(k1)]
                 for i in range(len(policies))],
        steps=steps, config=cfg)


def _q(params, cfg: FQEConfig, spec: Spec, obs: np.ndarray, actions_u: np.ndarray) -> np.ndarray:
    """[M, N, k] Q̂ of every member in params at obs [N, d_obs] and unit actions [N, k, d]."""
    apply = _apply(cfg, spec)
    k = actions_u.shape[1]
    rows = max(1, 65_536 // k)
    out = []
    for i in range(0, len(obs), rows):
        o = jnp.asarray(np.repeat(obs[i:i + rows, None, :], k, axis=1))
        out.append(np.asarray(apply(params, o, jnp.asarray(actions_u[i:i + rows], jnp.float32))))
    return np.concatenate(out, axis=1).astype(np.float64)


_APPLY: dict = {}


def _apply(cfg: FQEConfig, spec: Spec):
    key = (cfg, spec)
    if key not in _APPLY:
        _APPLY[key] = jax.jit(jax.vmap(lambda p, o, a: q_at(p, o, a, cfg, spec), in_axes=(0, None, None)))
    return _APPLY[key]
